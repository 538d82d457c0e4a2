"""What every command line built on jaxftc shares: the parser, the scenario options, exit codes.

Used by ``jaxftc`` itself (:mod:`jaxftc.cli`) and by the tools that add subcommands to it through
the ``jaxftc.commands`` entry-point group (see :func:`tool_commands`), so that all of them read
``--config``/``--set`` the same way, print help the same way, and turn bad input into one line on
stderr and exit code 2.

Exit codes (:data:`EXIT_USAGE`, :data:`EXIT_FAILED`, :data:`EXIT_INTERRUPTED`): 0 done; 2 bad
input (an option, a scenario value, a path, or a run too big for the memory), refused before
anything is compiled; 3 the run failed (non-finite or diverged; its outputs are written); 130
interrupted (Ctrl-C; what was finished is kept).
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import re
import sys
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

from jaxftc.fields import ScenarioError, _show, printable

from .interrupts import EXIT_INTERRUPTED as EXIT_INTERRUPTED
from .interrupts import CommandInterrupts, quit_interrupted
from .interrupts import SafeInterrupts as SafeInterrupts
from .interrupts import at_quit as at_quit

EXIT_USAGE = 2
"""Exit code of bad input: a bad option, scenario file or value (as argparse's own)."""
EXIT_FAILED = 3
"""Exit code of a run that failed: it went non-finite or diverged (its outputs are written)."""
COMMANDS_GROUP = "jaxftc.commands"
"""Entry-point group of the tools' subcommands: each names an ``add_parser(subparsers)``."""

_ROLE = re.compile(r":[\w:.-]+:`~?([^`<]*?)(?:\s*<[^`>]*>)?`")
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)
_INTERPRETED = re.compile(r"(?<![\w`])`([^`]+?)`(?:_)?(?![\w`])")
_EMPHASIS = re.compile(r"(?<![\w*])\*{1,2}([^\s*][^*]*?)\*{1,2}(?![\w*])")


def plain_text(rst: str) -> str:
    """A docstring's reStructuredText as plain text: roles, literals and emphasis unmarked.

    ``:mod:`~a.b``` becomes ``b``, ````x```` and ```x``` become ``x``, ``*x*`` becomes ``x``;
    the indentation common to its lines is removed (:func:`inspect.cleandoc`).
    """
    text = inspect.cleandoc(rst)
    text = _ROLE.sub(
        lambda m: m.group(1).rsplit(".", 1)[-1] if "~" in m.group(0) else m.group(1), text
    )
    text = _LITERAL.sub(r"\1", text)
    text = _INTERPRETED.sub(r"\1", text)
    return _EMPHASIS.sub(r"\1", text)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help with each option's default appended, ``(default: X)``, and paragraphs kept.

    Defaults that say nothing (``None``, ``False``, an empty list) are not shown: those options
    take their value from the scenario or the tool's configuration, and their help says so.
    """

    def _get_help_string(self, action):
        default = action.default
        if default is None or default is False or default == [] or default == ():
            return action.help
        return super()._get_help_string(action)

    def _fill_text(self, text, width, indent):
        paragraphs = re.split(r"\n\s*\n", text.strip())
        return "\n\n".join(
            super(HelpFormatter, self)._fill_text(p, width, indent) for p in paragraphs
        )


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` for jaxftc's commands.

    An error is one line on stderr and exit code :data:`EXIT_USAGE`; the description and epilog
    may be docstrings (reStructuredText, shown as plain text by :func:`plain_text`); the help
    uses :class:`HelpFormatter`. Pass it as ``parser_class`` to ``add_subparsers`` so that the
    subcommands' parsers are the same.
    """

    def __init__(self, *args, description=None, epilog=None, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(
            *args,
            description=None if description is None else plain_text(description),
            epilog=None if epilog is None else plain_text(epilog),
            **kwargs,
        )

    def error(self, message):  # one line, exit 2, like every other bad input
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def add_scenario_options(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeatable ``--set section.key=value``."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="scenario TOML (see `jaxftc scenario`; default: the default scenario, the paper's "
        "cart-pole)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one scenario value (TOML syntax; repeatable; default: none)",
    )


def load_scenario_args(args, extra_sections=()):
    """Validated ``(scenario, extras)`` from ``--config``/``--set`` (see :func:`scenario.load`);
    ``--config`` is checked first with :func:`input_file`."""
    from jaxftc.scenario import load

    extra_sections = tuple(extra_sections)
    if args.config is not None:
        _tool_tables_are_tables(input_file(args.config, "--config"), extra_sections)
    return load(args.config, args.overrides, extra_sections)


def _tool_tables_are_tables(path: Path, sections) -> None:
    """Refuse a tool's section that is not a table (``montecarlo = 3``): the tool's own
    validation expects one (an unreadable or invalid file is :func:`scenario.load`'s to say)."""
    import tomllib

    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return
    for name in sections:
        value = data.get(name, {})
        if not isinstance(value, dict):
            raise ScenarioError(
                f"[{printable(name)}] must be a table of key = value, got {printable(_show(value))}"
            )


def _reason(e: OSError) -> str:
    return e.strerror or type(e).__name__


def input_file(path, option: str = "--config") -> Path:
    """``path`` checked to be an existing, readable regular file.

    Raises:
        ScenarioError: one line naming ``option`` and the path.
    """
    if str(path) == "":
        raise ScenarioError(f"{option} '': an empty path (name a file)")
    p = Path(path)
    where = f"{option} {str(p)!r}"
    try:
        if not p.exists():
            raise ScenarioError(f"{where}: file not found")
        if p.is_dir():
            raise ScenarioError(f"{where}: is a directory, not a file")
        if not p.is_file():
            raise ScenarioError(f"{where}: not a regular file")
        with open(p, "rb") as f:
            f.read(1)
    except OSError as e:
        raise ScenarioError(f"{where}: cannot be read ({_reason(e)})") from None
    return p


def output_directory(path, option: str = "--out", files=(), dirs=()) -> Path:
    """``path`` checked to be a directory this process can create and write in, before
    anything is computed, so that a run never computes for minutes and then finds it cannot
    write its outputs.

    The missing directories are created, a probe file is written in ``path`` and removed, and
    the directories created are removed again: the file system is left as it was (the
    command creates the directory when it writes).

    Args:
        path: the directory.
        option: its option, in the message.
        files: names of the files the command writes in it: each, where it exists already,
            must be a regular file this process may overwrite.
        dirs: names of the directories the command writes in it: each, where it exists,
            must be a directory.

    Raises:
        ScenarioError: one line naming ``option`` and the path: it is empty, it (or a parent)
            is an existing file, it cannot be created or written, or an output file in it is
            a directory (an output directory a file).
    """
    if str(path) == "":
        raise ScenarioError(f"{option} '': an empty path (name a directory)")
    p = Path(path)
    where = f"{option} {str(p)!r}"
    for name in files:
        target = p / name
        if target.is_dir() or (target.exists() and not target.is_file()):
            kind = "a directory" if target.is_dir() else "not a regular file"
            raise ScenarioError(
                f"{where}: {str(target)!r} is {kind}; the command writes a file there"
            )
        if target.is_file() and not os.access(target, os.W_OK):
            raise ScenarioError(f"{where}: {str(target)!r} cannot be overwritten (read-only)")
    for name in dirs:
        target = p / name
        if target.exists() and not target.is_dir():
            raise ScenarioError(
                f"{where}: {str(target)!r} is a file; the command writes a directory there"
            )
    missing = []
    for parent in (p, *p.parents):
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                what = "is" if parent == p else f"is under {str(parent)!r}, which is"
                raise ScenarioError(f"{where}: {what} an existing file, not a directory")
            break
        missing.append(parent)
    try:
        for d in reversed(missing):
            try:
                d.mkdir()
            except OSError as e:
                raise ScenarioError(
                    f"{where}: cannot create the directory {str(d)!r} ({_reason(e)})"
                ) from None
        probe = p / f".jaxftc-write-probe-{os.getpid()}"
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise ScenarioError(f"{where}: cannot write in the directory ({_reason(e)})") from None
    finally:
        for d in missing:
            try:
                d.rmdir()
            except OSError:
                pass
    return p


def available_memory() -> int | None:
    """Bytes of memory this process may still allocate: ``MemAvailable`` (Linux), else the
    physical memory, capped by a cgroup (v2) limit; ``None`` when unknown."""
    found = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    found = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if found is None:
        try:
            found = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = Path("/sys/fs/cgroup/memory.current").read_text().strip()
        if limit != "max":
            found = min(found, max(int(limit) - int(used), 0))
    except (OSError, ValueError):
        pass
    return found


def size_text(n: float) -> str:
    """``n`` bytes in words: ``'3.2 GB'``."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    raise AssertionError  # unreachable


def trajectory_bytes(scenario, samples: int | None = None, loops: int = 1) -> int:
    """Bytes of ``loops`` recorded trajectories of ``scenario`` (:class:`~jaxftc.Trajectory`:
    two per-state arrays and 11 scalars per sample) of ``samples`` samples each (default every
    sample, ``scenario.n_steps``), and of the loop's per-sample inputs (time and sample index)."""
    n = scenario.n_steps if samples is None else samples
    itemsize = 8 if scenario.simulation.dtype == "float64" else 4
    per_sample = (2 * scenario.plant_model.n_states + 11) * itemsize
    return loops * n * per_sample + scenario.n_steps * (itemsize + 4)


def batch_bytes(scenario, loops: int) -> int:
    """Working memory of ``loops`` unrecorded loops of ``scenario`` run together (``vmap``):
    each loop's state and its step's temporaries (XLA:CPU's ``memory_analysis``: about 260 bytes
    per loop in float64; counted as 64 values), and the per-sample inputs."""
    itemsize = 8 if scenario.simulation.dtype == "float64" else 4
    return loops * 64 * itemsize + scenario.n_steps * (itemsize + 4)


def check_memory(needed: float, what: str, lower: str, available: int | None = None) -> None:
    """Refuse a run whose estimated memory ``needed`` (bytes) exceeds the available memory.

    Args:
        needed: the estimate, bytes.
        what: what needs it (``"the recorded trajectory (4e+10 samples)"``).
        lower: what lowers it, in words (``"lower simulation.duration"``).
        available: bytes (default :func:`available_memory`; unknown: no check).

    Raises:
        ScenarioError: one line with the estimate, the available memory and ``lower``.
    """
    available = available_memory() if available is None else available
    if math.isfinite(needed) and (available is None or needed <= available):
        return
    have = "any memory" if available is None else f"the {size_text(available)} available"
    raise ScenarioError(
        f"{what} would need about {size_text(needed)} of memory, more than {have}; {lower}"
    )


def enable_dtype(dtype: str) -> None:
    """Turn on 64-bit JAX when the run asks for float64 (must precede any JAX computation)."""
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)


COMPILATION_CACHE_ENV = "JAXFTC_COMPILATION_CACHE"
"""Environment variable: the directory of the persistent compilation cache, or ``off``."""


def compilation_cache_dir() -> Path | None:
    """Where the commands keep compiled XLA programs between runs: ``$JAXFTC_COMPILATION_CACHE``
    (``off``, ``0`` or empty: nowhere), else ``$XDG_CACHE_HOME/jaxftc/xla`` (default
    ``~/.cache/jaxftc/xla``)."""
    value = os.environ.get(COMPILATION_CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "no", "false") else Path(value)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxftc" / "xla"


def enable_compilation_cache(write: bool = True) -> Path | None:
    """Keep the compiled programs of this run for the next one (JAX's persistent compilation
    cache in :func:`compilation_cache_dir`): a command run again with the same configuration
    loads its programs instead of compiling them (seconds each). Call before any JAX
    computation. ``write=False``: read what is there, add nothing (processes that compile the
    same program at the same time as one that writes it).

    Returns:
        The directory, or ``None`` when the cache is off or the directory cannot be made.
    """
    import jax

    path = compilation_cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a cache is an optimisation: without one, every program compiles
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every program (the build's small ones too); none written by a reader.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0 if write else 1e9)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0 if write else 2**62)
    return path


def tool_entries(warn: bool = True) -> list[tuple[str, Callable]]:
    """``(command name, add_parser)`` of the installed tools (group :data:`COMMANDS_GROUP`).

    Args:
        warn: print one line on stderr for each entry point that cannot be loaded (it is left
            out either way).
    """
    found = []
    for ep in metadata.entry_points(group=COMMANDS_GROUP):
        try:
            found.append((ep.name, ep.load()))
        except (ImportError, AttributeError) as e:
            if warn:
                print(f"jaxftc: warning: command {ep.name!r} unavailable ({e})", file=sys.stderr)
    return found


def tool_commands(warn: bool = True) -> list[Callable]:
    """The ``add_parser`` functions of the installed tools (group :data:`COMMANDS_GROUP`);
    ``warn`` as :func:`tool_entries`."""
    return [add for _, add in tool_entries(warn)]


def tool_sections() -> tuple[str, ...]:
    """The scenario sections owned by the installed tools, in entry-point order.

    A tool declares them as the attribute ``sections`` (a tuple of names) of its ``add_parser``
    entry point; jaxftc's own commands accept and ignore these sections.
    """
    out: list[str] = []
    for add in tool_commands(warn=False):
        out += [s for s in getattr(add, "sections", ()) if s not in out]
    return tuple(out)


def tool_defaults(plant: str) -> list[tuple[str, dict, tuple[str, ...]]]:
    """The default tables of the installed tools' sections for ``plant``, in entry-point order.

    A tool declares them as the attribute ``defaults`` of its ``add_parser`` entry point: a
    function ``defaults(plant_name) -> {section: {key: value}}`` over the sections it owns
    (``None`` for a key whose default is computed from other settings). A tool that also reads
    a section another tool owns (``tune`` reads ``[montecarlo]``) lists it in its ``sections``
    or in the attribute ``reads`` (a tuple of section names).

    Returns:
        ``[(section, table, commands that read it: its owner first), ...]``.
    """
    entries = tool_entries(warn=False)
    out = []
    for name, add in entries:
        make = getattr(add, "defaults", None)
        if make is None:
            continue
        for section, table in make(plant).items():
            readers = (name,) + tuple(
                other
                for other, a in entries
                if other != name
                and section in (*getattr(a, "sections", ()), *getattr(a, "reads", ()))
            )
            out.append((section, dict(table), readers))
    return out


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_key(key: str) -> str:
    """``key`` as a TOML key: bare where it can be, else a quoted string."""
    from jaxftc.scenario import toml_value

    return key if _BARE_KEY.match(key) else toml_value(key)


def toml_inline(value) -> str:
    """``value`` as a TOML value; a mapping as an inline table ``{ k = v, ... }``."""
    from jaxftc.scenario import toml_value

    if isinstance(value, dict):
        inner = ", ".join(f"{toml_key(str(k))} = {toml_inline(v)}" for k, v in value.items())
        return f"{{ {inner} }}" if inner else "{}"
    if isinstance(value, (list, tuple)) and any(isinstance(v, dict) for v in value):
        return "[" + ", ".join(toml_inline(v) for v in value) + "]"
    return toml_value(value)


def toml_table(section: str, table: dict) -> str:
    """``[section]`` and its ``key = value`` lines (``None``: ``# key = ...``, commented out)."""
    lines = [f"[{toml_key(section)}]"]
    for key, value in table.items():
        if value is None:
            lines.append(f"# {toml_key(str(key))} = ...")
        else:
            lines.append(f"{toml_key(str(key))} = {toml_inline(value)}")
    return "\n".join(lines) + "\n"


def parse_bounds(texts, option: str = "--bound") -> dict[str, list[float]]:
    """``{name: [low, high]}`` from repeated ``NAME=LOW,HIGH`` options (the values' rules are
    the tool's to check)."""
    bounds = {}
    for text in texts:
        name, sep, pair = text.partition("=")
        parts = pair.split(",")
        try:
            if not sep or len(parts) != 2:
                raise ValueError
            bounds[name.strip()] = [float(parts[0]), float(parts[1])]
        except ValueError:
            raise ScenarioError(f"{option} {text!r}: must look like NAME=LOW,HIGH") from None
    return bounds


def run(func, args, final: bool = False) -> int:
    """Call ``func(args)``, turning input errors (a bad value, or a plant whose output is not
    decoupled: :class:`~jaxftc.nlga.DesignError`) into one line on stderr and exit code 2, and
    Ctrl-C at any moment into one line and exit code 130.

    On Ctrl-C the process ends at once (:func:`~jaxftc.cli.interrupts.quit_interrupted`,
    ``os._exit``), also when the interrupt was swallowed on the way (the command then ends with
    130 when it returns); the handling is :class:`~jaxftc.cli.interrupts.CommandInterrupts`.

    Args:
        func: the command, ``func(args) -> int``.
        args: its argument.
        final: this process ends when ``run`` returns (a console script, ``argv`` from the
            command line): its loops are then compiled as single kernels, over 512-bit vectors
            where the CPU has them (:func:`jaxftc.cli.layout.single_kernel_loops`,
            :func:`jaxftc.cli.layout.wide_vectors`: process-wide XLA options), and a Ctrl-C
            during the interpreter's shutdown (JAX's exit handlers run for up to a second) also
            exits 130, instead of being ignored. Otherwise the previous SIGINT handler is
            restored and the process's XLA options are left as they are.
    """
    with CommandInterrupts() as interrupts:
        try:
            if final:  # the whole process: before JAX starts its backend (children inherit it)
                from .layout import single_kernel_loops, wide_vectors

                single_kernel_loops()  # imports JAX: after the handler is in place
                wide_vectors()
            status = func(args)
            sys.stdout.flush()  # a full disk or a closed pipe on stdout: here, not at exit
        except Exception as e:
            if interrupts.requested:
                quit_interrupted()
            if _output_error(e):
                _discard_stdout()
                where = f" {printable(e.filename)!r}" if e.filename else " the output"
                print(f"jaxftc: error: cannot write{where}: {e.strerror}", file=sys.stderr)
                status = EXIT_USAGE
            elif _input_error(e):
                print(f"jaxftc: error: {printable(e)}", file=sys.stderr)
                status = EXIT_USAGE
            else:
                raise
        except BaseException as e:
            # A KeyboardInterrupt, or one that a C++ callback turned into another exception.
            if interrupts.requested or isinstance(e, KeyboardInterrupt):
                quit_interrupted()
            raise
        if interrupts.requested:
            quit_interrupted()
    if final:
        interrupts.quit_from_now_on()
    return status


_OUTPUT_ERRNOS = {"EPIPE", "ENOSPC", "EDQUOT", "EROFS", "EFBIG"}
"""Write errors of where the output goes (a closed pipe, a full or read-only disk, a file too
big): said in one line with exit code 2, like an ``--out`` that cannot be written."""


def _output_error(e: BaseException) -> bool:
    import errno

    codes = {getattr(errno, name) for name in _OUTPUT_ERRNOS if hasattr(errno, name)}
    return isinstance(e, OSError) and e.errno in codes


def _discard_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush of what could not be
    written does not fail again at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def _input_error(e: BaseException) -> bool:
    """Whether ``e`` is bad input: a :class:`ScenarioError`, or a
    :class:`~jaxftc.nlga.DesignError` (a plant whose output is not decoupled; looked up only
    where :mod:`jaxftc.nlga`, which imports JAX, was imported, as it must have been to raise
    one)."""
    if isinstance(e, ScenarioError):
        return True
    nlga = sys.modules.get("jaxftc.nlga")
    return nlga is not None and isinstance(e, nlga.DesignError)
