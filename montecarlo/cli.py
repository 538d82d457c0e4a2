"""``jaxftc montecarlo`` (and ``python -m montecarlo``): the robustness Monte Carlo.

Process layout. On a CPU the run is split, by default, over one process per usable core: this
process starts the others (``python -m montecarlo --resume DIR``, each pinned to its core with
``sched_setaffinity`` and given one XLA CPU device); every process claims whole chunks through
files in ``DIR/chunks`` and saves each when done; this one then writes the CSV and the
statistics while the second draws figures from the chunks on disk (each figure claimed by one
of the two, so the plots run beside the statistics on two cores). A run's
results depend on its index only (``montecarlo.engine``), and every process runs the same
one-device program, so the layout does not change them (bit for bit). With the compilation
cache on, that program is compiled once, by this process on every core, and the others load it
from the cache. It is the fastest way to
use several cores: XLA:CPU spreads the small kernels of one rollout step over its thread pool
when it may use several cores, and the hand-offs cost more than they save
(``benchmarks/montecarlo_throughput.py`` measures each layout). ``--local-processes 1`` runs in
this process only, on every core XLA is given; the default is one process wherever JAX has an
accelerator or ``XLA_FLAGS`` asks for several host devices.

Multi-host: start the same command on every host with ``--coordinator HOST:PORT
--num-processes P --process-id I`` (``jax.distributed.initialize``); every process computes its
shard of each chunk, process 0 writes the outputs. Without these options the run uses this
machine only.
"""

from __future__ import annotations

import argparse
import sys

from jaxftc.cli import layout
from jaxftc.cli.commandline import (
    ArgumentParser,
    SafeInterrupts,
    add_scenario_options,
    enable_compilation_cache,
    enable_dtype,
    load_scenario_args,
    output_directory,
    tool_sections,
)
from jaxftc.cli.commandline import run as run_cli

from . import config as _config

DEFAULT_OUT = "out/montecarlo"
DESCRIPTION = """\
Run every compensator on the same sampled scenarios (plant mismatch, measurement noise,
friction ageing: the [montecarlo] table of --config, see `jaxftc scenario`; the options below
win) and write runs.csv, summary.json, run.json and figures to --out. Ctrl-C keeps every
finished chunk: the same command (or --resume DIR) continues. The process layout and
multi-host runs are described in docs/montecarlo.md."""
FILES = ("config.toml", "run.json", "summary.json", "runs.csv")
"""Files ``jaxftc montecarlo`` writes in its output directory (checked before it runs; its
figures too, but their names are the report's)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_options(p)
    p.add_argument("--runs", type=int, default=None, metavar="N", help="runs (default: 1000)")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        metavar="C",
        help="most runs per compiled chunk, saved as one file (default: 256)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        metavar="S",
        help="root seed of the draws and the noise (default: simulation.seed)",
    )
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default=None,
        help="floating-point type of every run (default: the scenario's simulation.dtype, "
        "float64 unless set)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help=f"output (default: {DEFAULT_OUT})")
    p.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="complete the run in DIR (default: a new run in --out)",
    )
    p.add_argument("--json", action="store_true", help="print the summary on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="multi-host run: the address of process 0 (default: this machine only)",
    )
    p.add_argument(
        "--num-processes",
        type=int,
        default=None,
        metavar="P",
        help="multi-host run: the number of processes on all hosts (default: 1)",
    )
    p.add_argument(
        "--process-id",
        type=int,
        default=None,
        metavar="I",
        help="multi-host run: this process's index, 0 .. P - 1 (default: 0)",
    )
    p.add_argument(
        "--local-processes",
        type=int,
        default=None,
        metavar="P",
        help="processes on this machine, one pinned to each core (default: one per usable core "
        "on a CPU-only JAX, else 1; 1: this process only)",
    )
    # A process started by another to share its chunks (see the module docstring).
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)


def add_parser(subparsers) -> None:
    """Entry point of the ``jaxftc.commands`` group: adds ``montecarlo``."""
    p = subparsers.add_parser(
        "montecarlo",
        help="robustness Monte Carlo: paired compensators over sampled scenarios",
        description=DESCRIPTION,
    )
    add_arguments(p)
    p.set_defaults(func=command)


def defaults(plant: str) -> dict:
    """The ``[montecarlo]`` table of ``plant``'s default scenario, complete: the settings and
    every parameter's distribution (``seed`` follows ``simulation.seed``: ``None``)."""
    from jaxftc.scenario import default

    cfg = _config.from_tables(default(plant), {})
    table = {**cfg.settings(), **cfg.distribution.to_dict()}
    table["seed"] = None
    return {"montecarlo": table}


add_parser.sections = ("montecarlo",)  # the scenario table it owns (see jaxftc.cli)
add_parser.defaults = defaults  # its default table, for `jaxftc scenario`


def resolve(args) -> tuple[_config.MonteCarloConfig, str, bool]:
    """``(config, directory, resume)`` from the arguments, validated (ScenarioError)."""
    from jaxftc import ScenarioError

    for flag, value in (("--runs", args.runs), ("--chunk-size", args.chunk_size)):
        if value is not None and value <= 0:
            raise ScenarioError(f"{flag} = {value}: must be an integer >= 1")
    if args.seed is not None and args.seed < 0:
        raise ScenarioError(f"--seed = {args.seed}: must be an integer >= 0")
    for flag, value in (("--out", args.out), ("--resume", args.resume)):
        if value == "":
            raise ScenarioError(f"{flag} '': an empty path (name a directory)")
    if args.resume and args.out and args.out != args.resume:
        raise ScenarioError(f"--out {args.out!r} and --resume {args.resume!r}: give one directory")
    explicit = bool(
        args.config or args.overrides or args.runs or args.chunk_size or args.seed is not None
    ) or (args.dtype is not None)
    if args.resume and not explicit:
        from pathlib import Path

        stored = Path(args.resume) / "config.toml"
        if not stored.is_file():
            raise ScenarioError(f"--resume {args.resume!r}: no Monte Carlo there (no config.toml)")
        try:
            return _config.from_toml_file(stored), args.resume, True
        except (OSError, UnicodeDecodeError, ValueError) as e:  # TOMLDecodeError is a ValueError
            raise ScenarioError(f"--resume {args.resume!r}: unreadable config.toml ({e})") from None
    # Every tool's table is accepted (one file serves every command); [montecarlo] is read.
    sections = tuple(dict.fromkeys(("montecarlo", *tool_sections())))
    scenario, extras = load_scenario_args(args, extra_sections=sections)
    cfg = _config.from_tables(
        scenario,
        extras.get("montecarlo"),
        runs=args.runs,
        chunk_size=args.chunk_size,
        seed=args.seed,
        dtype=args.dtype,
    )
    return cfg, args.resume or args.out or DEFAULT_OUT, bool(args.resume)


def check_distributed(args) -> None:
    """Validate ``--coordinator``, ``--num-processes`` and ``--process-id`` (ScenarioError)."""
    from jaxftc import ScenarioError

    n, i, address = args.num_processes, args.process_id, args.coordinator
    if address is None:
        if n is not None or i is not None:
            raise ScenarioError(
                "--num-processes and --process-id: only with --coordinator HOST:PORT "
                "(one machine: --local-processes P)"
            )
        return
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ScenarioError(f"--coordinator {address!r}: must be HOST:PORT (a port 1-65535)")
    if n is not None and n < 1:
        raise ScenarioError(f"--num-processes = {n}: must be an integer >= 1")
    if i is not None and (i < 0 or (n is not None and i >= n)):
        top = "" if n is None else f" and < --num-processes = {n}"
        raise ScenarioError(f"--process-id = {i}: must be an integer >= 0{top}")


def check_local_processes(args) -> None:
    """Validate ``--local-processes`` against the other options and the cores (ScenarioError)."""
    from jaxftc import ScenarioError

    n = args.local_processes
    if n is None:
        return
    if args.coordinator or args.num_processes is not None or args.process_id is not None:
        raise ScenarioError(
            f"--local-processes {n}: starts its own processes; not with --coordinator, "
            "--num-processes or --process-id"
        )
    layout.check_count("--local-processes", n)


def worker_argv(directory: str, worker: int) -> list[str]:
    """The command line of local process ``worker``: the run stored in ``directory``."""
    return [sys.executable, "-m", "montecarlo", "--resume", str(directory), "--no-progress"] + [
        "--worker",
        str(worker),
    ]


def command(args) -> int:
    """Validate, then run (Ctrl-C: stops after the current chunk or output file, exit 130;
    ``--resume`` completes the run)."""
    if args.worker is not None:
        return _work(args)
    cfg, directory, resume = resolve(args)
    check_distributed(args)
    check_local_processes(args)
    from .runner import check_resources

    check_resources(cfg)
    if not args.process_id:  # process 0 writes the outputs
        output_directory(
            directory, "--resume" if resume else "--out", files=FILES, dirs=("chunks",)
        )
    if resume and not args.process_id:
        _say_where_it_resumes(cfg, directory)
    enable_dtype(cfg.dtype)
    cached = enable_compilation_cache(write=not args.process_id) is not None
    note = f"finished chunks kept; jaxftc montecarlo --resume {directory} completes the run"
    with SafeInterrupts("montecarlo", note=note) as interrupts:
        return _command_and_processes(args, cfg, directory, resume, interrupts, cached)


def _say_where_it_resumes(cfg, directory) -> None:
    """One line on stderr: the run continues, and how much of it is on disk already."""
    from . import store

    bounds = store.chunk_bounds(cfg.runs, store.balanced_chunk(cfg.runs, cfg.chunk_size))
    done = [b for k, b in enumerate(bounds) if store.chunk_path(directory, k).exists()]
    runs = sum(stop - start for start, stop in done)
    print(
        f"jaxftc montecarlo: resuming {directory}: {runs} of {cfg.runs} runs "
        f"({len(done)} of {len(bounds)} chunks) already done",
        file=sys.stderr,
        flush=True,
    )


def _work(args) -> int:
    """A local process started by another (``--worker I``): compute unclaimed chunks."""
    layout.pin_worker()
    cfg, directory, _ = resolve(args)
    enable_dtype(cfg.dtype)
    # The first process compiles the chunk program and writes it there; this one loads it.
    cached = enable_compilation_cache(write=False) is not None
    from .runner import work

    def check():
        interrupts.check()
        layout.stop_if_parent_gone()

    with SafeInterrupts("montecarlo") as interrupts:
        # Process 1 also draws figures, shared with the first process (run: plots_elsewhere).
        work(
            cfg,
            directory,
            check_interrupt=check,
            plots=args.worker == 1,
            process=args.worker,
            compiled_elsewhere=cached,
        )
    return 0


def _command_and_processes(args, cfg, directory, resume, interrupts, cached) -> int:
    coordinated = bool(args.coordinator) or args.num_processes is not None
    processes = layout.choose(args.local_processes, coordinated)
    local = None
    if processes > 1:
        from . import store
        from .store import balanced_chunk, chunk_bounds

        store.claim(directory, cfg, resume)
        # No more processes than chunks left to compute.
        bounds = chunk_bounds(cfg.runs, balanced_chunk(cfg.runs, cfg.chunk_size))
        left = store.chunks_left(directory, len(bounds))
        processes = max(min(processes, left), 1)
    if processes > 1:
        store.clear_claims(directory)
        # With a compilation cache, this process compiles on every core for all of them.
        local = layout.LocalProcesses(
            lambda i: worker_argv(directory, i), processes, pin_later=cached
        )
    try:
        status = _command(args, cfg, directory, resume, interrupts.check, local, processes)
    except BaseException:
        if local is not None:
            local.stop()
        raise
    finally:
        layout.unpin()  # a caller of main() gets its cores back
    if local is not None:
        for line in local.failures():
            print(f"montecarlo: warning: {line} (its work was done here)", file=sys.stderr)
    return status


def _command(args, cfg, directory, resume, check_interrupt, local, processes) -> int:
    if args.coordinator or args.num_processes:
        import jax

        try:
            jax.distributed.initialize(
                coordinator_address=args.coordinator,
                num_processes=args.num_processes,
                process_id=args.process_id,
            )
        except (RuntimeError, ValueError) as e:  # no coordinator there, a timeout, ...
            from jaxftc import ScenarioError

            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ScenarioError(
                f"--coordinator {args.coordinator!r}: jax.distributed.initialize failed ({first})"
            ) from None
    from .processes import Processes
    from .runner import run

    summary = run(
        cfg,
        directory,
        resume=resume,
        progress=not args.no_progress,
        check_interrupt=check_interrupt,
        processes=Processes.beside(local, processes),
    )
    import jax

    if jax.process_index() != 0:
        return 0
    if args.json:
        from pathlib import Path

        print(Path(directory, "summary.json").read_text(), end="")
    else:
        per = summary["compensators"]
        unit = cfg.scenario.plant_model.output_unit
        line = ", ".join(
            f"{c} {per[c]['tracking_rmse']['median']:.4g} {unit} "
            f"({per[c]['failure_rate']:.1%} failed)"
            for c in per
        )
        print(f"median tracking RMSE: {line} -> {directory}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    def parse_and_run(argv):
        parser = ArgumentParser(prog="python -m montecarlo", description=DESCRIPTION)
        add_arguments(parser)
        return command(parser.parse_args(argv))

    return run_cli(parse_and_run, argv, final=argv is None)


__all__ = ["add_parser", "command", "main"]
