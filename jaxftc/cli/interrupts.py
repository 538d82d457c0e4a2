"""Ctrl-C in jaxftc's commands: one line, exit code :data:`EXIT_INTERRUPTED`, what is finished
kept.

Three pieces, from the process's start to its end: :func:`quit_while_importing` (a Ctrl-C
while a command's modules are still importing), :class:`CommandInterrupts` (the handler of a
running command, :func:`jaxftc.cli.commandline.run`'s) with :class:`SafeInterrupts` (the blocks
where a command acts on it only at its safe points), and :func:`at_quit` (what runs when an
interrupt ends the process at once).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable

EXIT_INTERRUPTED = 130
"""Exit code of Ctrl-C (128 + SIGINT, as a shell reports it)."""

COMMAND_MODULES = frozenset(
    {
        "jaxftc",
        "jaxftc.cli",
        "montecarlo",
        "montecarlo.cli",
        "tuning",
        "tuning.cli",
        "tuning.compare",
        "tuning.compare.cli",
    }
)
"""The modules that ``python -m`` runs as one of jaxftc's commands."""


def python_module() -> str | None:
    """The module this process runs as ``python -m MODULE`` (read from the interpreter's own
    arguments, ``sys.orig_argv``), or ``None`` for a script, ``-c`` or a console script."""
    argv = iter(list(getattr(sys, "orig_argv", ()))[1:])
    for a in argv:  # the interpreter's options, up to the module or script
        if a == "-m":
            return next(argv, None)
        if a.startswith("-m"):
            return a[2:]
        if a in ("-X", "-W"):
            next(argv, None)
        elif not a.startswith("-") or a.startswith("-c"):
            return None
    return None


def command_process() -> bool:
    """Whether this process is one of the command lines built on jaxftc (the ``jaxftc``
    console script, or ``python -m`` one of :data:`COMMAND_MODULES`), not a Python program
    that imports their modules."""
    if os.path.basename(sys.argv[0] if sys.argv else "") == "jaxftc":
        return True
    return python_module() in COMMAND_MODULES


def _interrupted_while_importing(signum, frame):
    os.write(2, b"jaxftc: interrupted\n")
    os._exit(EXIT_INTERRUPTED)


def quit_while_importing() -> None:
    """In a command's own process (:func:`command_process`), make a Ctrl-C that comes before
    :func:`jaxftc.cli.commandline.run` installs its handler (while the command's modules
    import: JAX takes seconds) one line and exit code :data:`EXIT_INTERRUPTED`, not a
    ``KeyboardInterrupt`` traceback. Called first thing by the modules a command starts from
    (:mod:`jaxftc.cli`, the tools' packages); a program that imports them keeps its own SIGINT
    handling, and so does a process whose SIGINT handler is not Python's default."""
    if not command_process() or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupted_while_importing)


_saved_note: str | None = None
"""What :func:`quit_interrupted` adds to its line: the note of the :class:`SafeInterrupts`
block that the interrupt left (where what is done was saved, how to continue)."""


_at_quit: list[Callable[[], None]] = []
"""Called by :func:`quit_interrupted` before the process ends (:func:`at_quit`)."""


def at_quit(func: Callable[[], None]) -> None:
    """Have ``func()`` run when an interrupt ends the process at once (:func:`quit_interrupted`,
    which skips ``finally`` blocks): quick, and safe in a signal handler (it may run in one).
    :class:`jaxftc.cli.layout.LocalProcesses` uses it to pass the interrupt to the processes it
    started, whichever way the first one ends."""
    _at_quit.append(func)


def quit_interrupted() -> None:
    """Say so (one line), flush, and end the process with :data:`EXIT_INTERRUPTED` at once.

    ``os._exit``: the interrupt may have come while XLA was still computing on its own threads
    (asynchronous dispatch), and tearing the interpreter down under them crashes (a segfault,
    exit 139). What a command had finished is on disk already (written atomically)."""
    for func in _at_quit:
        try:
            func()
        except Exception:  # noqa: BLE001 - the process ends now whatever a hook does
            pass
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    note = _saved_note or (_sigint.deferred.note if _sigint and _sigint.deferred else None)
    os.write(2, ("jaxftc: interrupted" + (f" ({note})" if note else "") + "\n").encode())
    os._exit(EXIT_INTERRUPTED)


class _Sigint:
    """The SIGINT handler of :class:`CommandInterrupts`: remembers the interrupt (so that one
    raised where Python ignores exceptions, in a ``__del__`` or a weakref callback, still ends
    the command with 130), raises ``KeyboardInterrupt`` unless a :class:`SafeInterrupts` block
    defers it, and quits at once on a second Ctrl-C."""

    def __init__(self):
        self.requested = False
        self.deferred: SafeInterrupts | None = None

    def __call__(self, signum, frame):
        if self.requested:
            quit_interrupted()
        self.requested = True
        if self.deferred is not None:
            self.deferred._announce()
            return
        if _importing(frame):
            # A KeyboardInterrupt in a module's import can reach a C extension's initialisation
            # (numpy's, jaxlib's), which prints it as a traceback or crashes (a segfault);
            # nothing is done yet: quit now.
            quit_interrupted()
        raise KeyboardInterrupt


_sigint: _Sigint | None = None


def _importing(frame) -> bool:
    """Whether ``frame`` (the main thread's, in a signal handler) is inside an import."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib._bootstrap"):
            return True
        frame = frame.f_back
    return False


class SafeInterrupts:
    """Ctrl-C as a request, acted on where the command says it is safe (a context manager).

    Inside the ``with`` block (in a command: :class:`CommandInterrupts`) the first SIGINT only
    records the request; the command calls :meth:`check` between its stages (after a chunk is
    saved, between output files), which raises ``KeyboardInterrupt`` there, never in the middle
    of an XLA computation. A second SIGINT quits at once (exit code 130). Outside a command it only
    provides :meth:`check` of a request that never comes.

    Args:
        what: the command's name in the message.
        note: added to the final line (``jaxftc: interrupted (NOTE)``) when the interrupt ends
            the command from this block: where what is done was saved, how to continue.
        announce_after: seconds after the first Ctrl-C at which a line says the command is
            stopping at the next safe point (a second Ctrl-C quits now); ``None``: at once.
            A command whose safe point comes sooner prints only the final line.
    """

    def __init__(self, what: str = "jaxftc", note: str | None = None, announce_after=None):
        self.what, self.note, self.announce_after = what, note, announce_after
        self._timer = None

    @property
    def requested(self) -> bool:
        return _sigint is not None and _sigint.requested

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` if Ctrl-C was pressed."""
        if self.requested:
            self._cancel()
            raise KeyboardInterrupt

    def _announce(self) -> None:
        # os.write, not print: the handler may run while the main thread is inside a write to
        # sys.stderr (the progress bar), and a buffered stream is not reentrant.
        line = (
            f"\n{self.what}: interrupt: stopping at the next safe point, what is finished is "
            "kept (Ctrl-C again to quit now)\n"
        ).encode()
        if self.announce_after is None:
            os.write(2, line)
            return

        def late():
            if _sigint is not None and _sigint.deferred is self:
                os.write(2, line)

        self._timer = threading.Timer(self.announce_after, late)
        self._timer.daemon = True
        self._timer.start()

    def _cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def __enter__(self):
        if _sigint is not None:
            _sigint.deferred = self
        return self

    def __exit__(self, exc_type, exc, tb):
        global _saved_note
        self._cancel()
        if _sigint is not None and _sigint.deferred is self:
            _sigint.deferred = None
            if exc_type is not None and issubclass(exc_type, KeyboardInterrupt):
                _saved_note = self.note
        return False


class CommandInterrupts:
    """Ctrl-C during one command (a context manager; :func:`jaxftc.cli.commandline.run`'s).

    In the main thread, the ``with`` block has SIGINT handled by a handler that remembers the
    interrupt (:attr:`requested`), raises ``KeyboardInterrupt`` unless a :class:`SafeInterrupts`
    block defers it, quits at once inside an import or on a second Ctrl-C; and a
    ``KeyboardInterrupt`` raised where Python ignores exceptions (a ``__del__``, a weakref or gc
    callback) quits at once. Leaving the block restores the previous handlers. In another
    thread it handles nothing (only the main thread receives signals).
    """

    def __init__(self):
        self._handler = _Sigint()
        self._main_thread = threading.current_thread() is threading.main_thread()
        self._previous = None
        self._previous_hook = sys.unraisablehook

    @property
    def requested(self) -> bool:
        """Whether Ctrl-C was pressed inside the block."""
        return self._handler.requested

    def _unraisable(self, u):
        # The KeyboardInterrupt of a Ctrl-C raised where Python ignores exceptions (a gc or
        # weakref callback, a __del__): quit now, instead of a traceback and a command that
        # goes on.
        if (
            self._handler.requested
            and u.exc_type is not None
            and issubclass(u.exc_type, KeyboardInterrupt)
        ):
            quit_interrupted()
        self._previous_hook(u)

    def __enter__(self):
        global _sigint, _saved_note
        _saved_note = None
        self._previous_hook = sys.unraisablehook
        if self._main_thread:
            self._previous = signal.signal(signal.SIGINT, self._handler)
            _sigint = self._handler
            sys.unraisablehook = self._unraisable
        return self

    def __exit__(self, exc_type, exc, tb):
        global _sigint
        if self._main_thread:
            _sigint = None
            signal.signal(signal.SIGINT, self._previous)
            sys.unraisablehook = self._previous_hook
        return False

    def quit_from_now_on(self) -> None:
        """After the block, in a process that ends now: a Ctrl-C during the interpreter's
        shutdown (JAX's exit handlers run for up to a second) also quits with
        :data:`EXIT_INTERRUPTED`, instead of being ignored."""
        if self._main_thread:
            signal.signal(signal.SIGINT, _exit_interrupted)


def _exit_interrupted(signum, frame):
    quit_interrupted()
