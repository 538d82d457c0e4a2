"""The local process layout of jaxftc's commands: one pinned process per usable core.

On XLA:CPU one process per core, each pinned to its core (``sched_setaffinity``) with one XLA
CPU device, is the fastest way to use several cores for jaxftc's work (many small kernels per
rollout step: a thread pool's hand-offs cost more than they save;
``benchmarks/montecarlo_throughput.py`` measures the layouts). The first process starts the
others (:class:`LocalProcesses`) and they share the work through claim files in the output
directory (``jaxftc montecarlo``: chunks; ``jaxftc compare``: jobs). Every process runs the
same one-device programs, so the layout does not change a result.

The default is one process wherever that layout cannot be had or is not known to be faster
(:func:`default_processes`).
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable
from pathlib import Path

from .interrupts import at_quit

_BEFORE_PIN: list[int] | None = None  # the usable CPUs before pin_first pinned this process


def usable_cpus() -> list[int]:
    """The logical CPUs this process may run on (before :func:`pin_first`, if it ran)."""
    if _BEFORE_PIN is not None:
        return list(_BEFORE_PIN)
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def pin(cpu: int) -> None:
    """Run this process on logical CPU ``cpu`` only (where the OS can)."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})


def backend_started() -> bool:
    """Whether JAX has started its backend in this process (the command was called from a
    program that already computed with JAX): then it cannot be given one device per core, and
    the work stays in this process.

    JAX has no public query for it; its option ``jax_num_cpu_devices`` tells: JAX refuses to
    change it once the backend has started (``RuntimeError``), so a change is tried, and undone.
    """
    import jax

    try:
        devices = jax.config.jax_num_cpu_devices
    except AttributeError:  # pragma: no cover - a JAX without the option
        return False
    try:
        jax.config.update("jax_num_cpu_devices", devices + 1)
    except RuntimeError:
        return True
    jax.config.update("jax_num_cpu_devices", devices)
    return False


def cpu_only() -> bool:
    """Whether JAX will run on the CPU alone: ``JAX_PLATFORMS`` unset or ``cpu``, and (unset)
    no JAX plugin for an accelerator installed."""
    platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
    if platforms:
        return platforms == "cpu"
    from importlib import metadata, util

    return not (metadata.entry_points(group="jax_plugins") or util.find_spec("libtpu") is not None)


def default_processes(coordinated: bool = False) -> int:
    """How many local processes share the work when the user did not say: one per usable core
    on a CPU-only JAX; 1 under ``jax.distributed`` (``coordinated``), where ``XLA_FLAGS`` sets a
    host device count, where ``JAX_PLATFORMS`` names another platform, or where a JAX plugin
    for an accelerator is installed."""
    if coordinated:
        return 1
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return 1
    return len(usable_cpus()) if cpu_only() else 1


SINGLE_KERNEL_LOOPS = (
    "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"
)
"""The XLA:CPU option that compiles a loop (a rollout's ``lax.scan``) into one kernel: no
dispatch of each step's kernels by the runtime, one thread per loop. The benchmarks' XLA mode
``fused-loop``: in the closed-loop benchmark the fastest one-device mode from B = 1 to a few
hundred runs (10-40x at B = 1), about even at thousands; measured interleaved, 0.82x the Monte
Carlo's chunks and 0.71x a short ``jaxftc tune``. :func:`jaxftc.cli.commandline.run` sets it for
every command run as a process."""


def single_kernel_loops() -> bool:
    """Compile this process's loops into single kernels (:data:`SINGLE_KERNEL_LOOPS`, added
    to ``XLA_FLAGS``; processes started from here inherit it), on a CPU-only JAX whose backend
    has not started yet, unless the user's ``XLA_FLAGS`` already pass backend options.

    Results: float64 agrees with the default compilation to rounding (about 1e-15 relative
    per run metric); float32 differs at float32 rounding, which a stick-slip run can amplify
    (a few runs in a thousand of the default Monte Carlo by more than 1e-3 relative in their
    tracking RMSE, rarely by percent): every process of one command compiles the same way, so
    no layout changes a bit, but a float32 run of the library in a Python session (default
    XLA options) is another realisation of the rounding.

    Returns:
        Whether the option is in effect for the programs this process compiles from now on.
    """
    return _add_xla_flag(SINGLE_KERNEL_LOOPS, "xla_backend_extra_options")


def single_kernel_loops_in_effect() -> bool:
    """Whether this process's ``XLA_FLAGS`` hold :data:`SINGLE_KERNEL_LOOPS` (``run.json``)."""
    return _in_effect(SINGLE_KERNEL_LOOPS)


def _in_effect(flag: str) -> bool:
    return flag in os.environ.get("XLA_FLAGS", "").split()


def _add_xla_flag(flag: str, users_key: str, applies: Callable[[], bool] = lambda: True) -> bool:
    # Into XLA_FLAGS (for this process's programs and its children's), while JAX's backend has
    # not started, on a CPU-only JAX, where ``applies()``, unless the user's XLA_FLAGS already
    # set ``users_key``.
    if _in_effect(flag):
        return True
    flags = os.environ.get("XLA_FLAGS", "")
    if users_key in flags or backend_started() or not cpu_only() or not applies():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return True


WIDE_VECTORS = "--xla_cpu_prefer_vector_width=512"
"""The XLA:CPU option that vectorises kernels over 512-bit registers (16 float32 or 8 float64
lanes) where XLA's default is 256 bits. On the AVX-512 development VM (one pinned core, the
cart-pole rollout, counter noise): 0.70-0.85x the time per run-step from B = 64 to 4096 in both
dtypes (B = 4096: float32 46 -> 34 ns, float64 88 -> 68 ns), about even at B = 1; measured
interleaved, 0.78x the 10,000-run Monte Carlo's chunks (median of 3 rounds). A rollout step is
long chains of dependent element-wise operations, so twice the lanes per instruction is nearly
twice the work per chain. :func:`jaxftc.cli.commandline.run` sets it beside
:data:`SINGLE_KERNEL_LOOPS` on CPUs with AVX-512 (:func:`has_avx512`)."""


def has_avx512() -> bool:
    """Whether this machine's CPUs have AVX-512 (``avx512f`` in ``/proc/cpuinfo``; ``False``
    where that cannot be read)."""
    from .provenance import cpuinfo_field

    return "avx512f" in (cpuinfo_field("flags") or "").split()


def wide_vectors() -> bool:
    """Vectorise this process's kernels over 512-bit registers (:data:`WIDE_VECTORS`, added to
    ``XLA_FLAGS``; processes started from here inherit it), on a CPU-only JAX whose backend has
    not started yet, on CPUs with AVX-512, unless the user's ``XLA_FLAGS`` choose a vector
    width.

    Results: float64 agrees with 256-bit vectors to rounding; float32 differs at float32
    rounding, as for :func:`single_kernel_loops` (1,000 default Monte Carlo runs: 91 % of the
    run metrics equal to the bit, 0.2 % different by more than 1e-3 relative, the largest by
    1.5 %).

    Returns:
        Whether the option is in effect for the programs this process compiles from now on.
    """
    return _add_xla_flag(WIDE_VECTORS, "xla_cpu_prefer_vector_width", has_avx512)


def wide_vectors_in_effect() -> bool:
    """Whether this process's ``XLA_FLAGS`` hold :data:`WIDE_VECTORS` (``run.json``)."""
    return _in_effect(WIDE_VECTORS)


def command_xla_flags() -> str:
    """The XLA flags a command adds on this machine where the user's ``XLA_FLAGS`` set none
    of their options (:func:`single_kernel_loops`, :func:`wide_vectors`; the benchmarks'
    ``commands`` mode)."""
    return " ".join([SINGLE_KERNEL_LOOPS] + ([WIDE_VECTORS] if has_avx512() else []))


def loops_text() -> str:
    """How loops compile, in words (first progress line)."""
    text = "loops as single kernels" if single_kernel_loops_in_effect() else "default XLA loops"
    return f"{text}, 512-bit vectors" if wide_vectors_in_effect() else text


def choose(requested: int | None, coordinated: bool = False) -> int:
    """The number of local processes: ``requested`` (a ``--local-processes``), else
    :func:`default_processes`; 1 wherever JAX has already started in this process (it cannot be
    given one device per core then)."""
    if backend_started():
        return 1
    return requested or default_processes(coordinated)


def claim(path: Path, done: Callable[[], bool]) -> bool:
    """Claim a piece of shared work for this process: ``True`` when ``done()`` is false and no
    other process holds the claim file ``path`` (created atomically, ``O_EXCL``, holding this
    process's pid). A claim made just as another process finished the work is dropped again;
    whoever finishes the work removes the claim after its output is written."""
    if done():
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(str(os.getpid()))
    if done():  # finished (and its claim dropped) between the two checks
        path.unlink(missing_ok=True)
        return False
    return True


def held_elsewhere(path: Path) -> bool:
    """Whether another live process holds the claim file ``path`` (:func:`claim`)."""
    try:
        pid = int(path.read_text() or 0)
    except (OSError, ValueError):
        return False
    if not pid or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - a process of another user
        return True
    return True


def stop_if_parent_gone() -> None:
    """In a process :class:`LocalProcesses` started: raise ``KeyboardInterrupt`` (stop, as on
    Ctrl-C) once the first process has exited."""
    if parent_gone():
        raise KeyboardInterrupt


def check_count(flag: str, n: int | None) -> None:
    """Refuse a process count outside 1 .. usable cores (ScenarioError naming ``flag``)."""
    if n is None:
        return
    cpus = usable_cpus()
    if n < 1 or n > len(cpus):
        from jaxftc.scenario import ScenarioError

        raise ScenarioError(
            f"{flag} = {n}: must be an integer from 1 to {len(cpus)} "
            "(the cores this process may use)"
        )


def pin_first(now: bool = True) -> None:
    """Make this process the first of the layout: one XLA CPU device, pinned to the first
    usable core. Must run before JAX starts its backend here.

    Args:
        now: pin now; ``False``: later, by :func:`pin_every_thread`. JAX's thread pools then
            start sized for every core, and XLA compiles on all of them: the first process
            compiles the program that all load (``jaxftc montecarlo``'s chunk) in 3.9 s
            instead of 6.3 s pinned, or 5.1 s pinned at the start and unpinned for the
            compile (XLA had sized its compile pool by the one core); one measurement each
            on the 2-core development VM. Pinned afterwards, it computes as fast.
    """
    global _BEFORE_PIN
    cpus = usable_cpus()
    if now:
        pin(cpus[0])
    _BEFORE_PIN = cpus
    import jax

    jax.config.update("jax_num_cpu_devices", 1)


def unpin() -> None:
    """Undo :func:`pin_first`: this process may use every core it could before (JAX keeps the
    one device it started with)."""
    global _BEFORE_PIN
    if _BEFORE_PIN is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(_BEFORE_PIN))
    _BEFORE_PIN = None


def pin_every_thread() -> None:
    """Pin every thread of this process (Linux: ``/proc/self/task``; elsewhere the calling
    one) to the first usable core: after :func:`pin_first` with ``now=False``, once the work
    that uses every core is done."""
    if _BEFORE_PIN is None or not hasattr(os, "sched_setaffinity"):
        return
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        threads = [0]
    for tid in threads:
        try:
            os.sched_setaffinity(tid, {_BEFORE_PIN[0]})
        except OSError:  # the thread ended meanwhile
            pass


def pin_worker() -> None:
    """In a process :class:`LocalProcesses` started: pin it to the core it was given."""
    cpu = os.environ.get("JAXFTC_PIN_CPU")
    if cpu is not None:
        pin(int(cpu))


def parent_gone() -> bool:
    """In a process :class:`LocalProcesses` started: whether the first process has exited."""
    parent = int(os.environ.get("JAXFTC_PARENT_PID", "0"))
    return bool(parent) and os.getppid() != parent


class LocalProcesses:
    """Processes ``1 .. P-1`` of a layout (``argv_of(i)`` is process ``i``'s command line),
    each pinned to its own core by itself (:func:`pin_worker`); this one is process 0, pinned
    to the first core (:func:`pin_first`, unless done already; ``pin_later``: by
    :func:`pin_every_thread`, after the work that uses every core). Must start before JAX starts
    its backend here, or after :func:`pin_first`. Each one's stderr goes to a temporary file, shown
    when it fails. They run in sessions of their own, so that Ctrl-C reaches this process
    alone: it asks them to stop (:meth:`stop`); and each stops by itself, after its current
    piece of work, when this process is gone (:func:`parent_gone`)."""

    def __init__(
        self, argv_of: Callable[[int], list[str]], processes: int, pin_later: bool = False
    ):
        import tempfile

        self.pin_later = pin_later
        self.usable = usable_cpus()
        self.cpus = self.usable[:processes]
        env = dict(os.environ)
        env["XLA_FLAGS"] = " ".join(
            f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f
        )
        env["JAX_NUM_CPU_DEVICES"] = "1"
        env["JAXFTC_PARENT_PID"] = str(os.getpid())
        self.logs, self.children = [], []
        for i in range(1, processes):
            log = tempfile.TemporaryFile()
            env["JAXFTC_PIN_CPU"] = str(self.cpus[i])
            self.children.append(
                subprocess.Popen(
                    argv_of(i),
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=log,
                    # A terminal's Ctrl-C reaches this process only; it stops the others
                    # itself (stop), once each.
                    start_new_session=True,
                )
            )
            self.logs.append(log)
        at_quit(self.interrupt)  # a quit-at-once (a Ctrl-C in an import, a second one) too
        if not backend_started():
            pin_first(now=not pin_later)

    def release(self) -> None:
        """Let this process use every usable core again (the others have exited)."""
        unpin()

    def running(self) -> bool:
        return any(c.poll() is None for c in self.children)

    def interrupt(self) -> None:
        """Ask the others to stop after their current piece of work (SIGINT), not waiting."""
        import signal

        for c in self.children:
            if c.returncode is None:
                try:
                    c.send_signal(signal.SIGINT)
                except OSError:  # pragma: no cover - gone meanwhile
                    pass

    def stop(self, timeout: float = 60.0) -> None:
        """:meth:`interrupt`, then wait; kill those that have not stopped after ``timeout``
        seconds."""
        import time

        self.interrupt()
        end = time.monotonic() + timeout
        for c in self.children:
            try:
                c.wait(max(end - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                c.kill()
                c.wait()

    def failures(self) -> list[str]:
        """One line per process that did not exit 0: its code and last line of stderr."""
        out = []
        for i, (c, log) in enumerate(zip(self.children, self.logs, strict=True), start=1):
            code = c.wait()
            if code:
                log.seek(0)
                lines = log.read().decode(errors="replace").strip().splitlines()
                out.append(f"process {i} exited with {code}" + (f": {lines[-1]}" if lines else ""))
        return out


def layout_text(processes: int, devices: int) -> str:
    """The layout in words (first progress line, ``run.json``)."""
    if processes > 1:
        return f"{processes} processes pinned to one core each, 1 XLA device each"
    return f"1 process, {devices} XLA device{'s' if devices > 1 else ''}"
