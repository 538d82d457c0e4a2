"""``jaxftc compare`` (and ``python -m tuning.compare``): which friction estimator should I use?

For each plant and estimator: tune the estimator's gains with ``jaxftc tune``'s optimiser, the
same objective, training runs and step budget for every one; then evaluate every estimator,
tuned and at its defaults, on the same held-out ``jaxftc montecarlo`` runs (common random
numbers), with the friction-ageing analysis. Writes ``leaderboard.md``, ``leaderboard.json``,
``leaderboard.csv`` and plots in ``--out``.

Ctrl-C stops at the next tuning step or Monte Carlo chunk (exit code 130; a second Ctrl-C quits
at once): the same command (or ``--resume DIR`` with the same options) continues the
comparison, keeping the finished jobs and the saved steps and chunks of those begun.

Settings: the ``[compare]`` table (see :mod:`tuning.compare.config`) and the options below
(which win). ``--config`` gives a scenario (and its ``[montecarlo]`` table) for its own plant;
other plants use their defaults (``jaxftc scenario --plant P``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jaxftc.cli import layout
from jaxftc.cli.commandline import (
    ArgumentParser,
    SafeInterrupts,
    add_scenario_options,
    enable_dtype,
    load_scenario_args,
    output_directory,
    tool_sections,
)
from jaxftc.cli.commandline import run as run_cli

DEFAULT_OUT = "out/compare"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_options(p)
    p.add_argument(
        "--plant",
        action="append",
        default=None,
        metavar="P",
        help="plant to compare on (repeatable; default: every shipped plant, or the --config "
        "file's plant)",
    )
    p.add_argument(
        "--estimators",
        metavar="A,B",
        help="estimators to tune and rank (default: every registered estimator a controller "
        "can run: nlga,model,eso,dob,kalman,super_twisting and any added with "
        "jaxftc.estimators.register; none and oracle are always evaluated as references)",
    )
    p.add_argument("--tune-steps", type=int, metavar="N", help="optimiser steps each (default: 30)")
    p.add_argument("--batch", type=int, metavar="B", help="training runs per step (default: 16)")
    p.add_argument(
        "--runs", type=int, metavar="N", help="held-out Monte Carlo runs (default: 1000)"
    )
    p.add_argument("--seed", type=int, metavar="S", help="training root seed (default: 0)")
    p.add_argument(
        "--objective",
        metavar="SPEC",
        help="tuning objective of every estimator, as jaxftc tune's (default: "
        "compensator_estimate, the mean square error of the applied friction estimate)",
    )
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default=None,
        help="floating-point type of every run (default: float32, unless the scenario sets "
        "simulation.dtype)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help=f"output (default: {DEFAULT_OUT})")
    p.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the comparison in DIR (default: a new one in --out)",
    )
    p.add_argument("--json", action="store_true", help="print leaderboard.json on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--local-processes",
        type=int,
        default=None,
        metavar="P",
        help="processes sharing the jobs, one pinned to each core (default: one per usable "
        "core on a CPU-only JAX, else 1; 1: this process only)",
    )
    # A process started by another to share its jobs (jaxftc.cli.layout).
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)


def add_parser(subparsers) -> None:
    """Entry point of the ``jaxftc.commands`` group: adds ``compare``."""
    p = subparsers.add_parser(
        "compare",
        help="tune every friction estimator alike and rank them on the same Monte Carlo",
        description=__doc__,
    )
    add_arguments(p)
    p.set_defaults(func=command)


def defaults(plant: str) -> dict:
    """The default ``[compare]`` table (``plants`` follows ``--config``/``--plant``: ``None``)."""
    from .config import CompareConfig

    d = CompareConfig(plants=()).to_dict()
    d["plants"] = None
    return {"compare": d}


# The table it owns, its defaults (`jaxftc scenario`), and the one it reads too ([montecarlo]:
# the distribution and horizon of the training and held-out runs).
add_parser.sections = ("compare",)
add_parser.defaults = defaults
add_parser.reads = ("montecarlo",)


def resolve(args):
    """``(config, scenarios, montecarlo tables, directory, resume, tables)``, validated."""
    from jaxftc import ScenarioError, default_scenario, estimators, plants

    from .config import from_table

    if args.resume and args.out and args.out != args.resume:
        raise ScenarioError(f"--out {args.out!r} and --resume {args.resume!r}: give one directory")
    # Every tool's table is accepted (a `jaxftc scenario` file has them all); [tuning] is not
    # read: every estimator is tuned with the settings of [compare].
    scenario, extras = load_scenario_args(args, extra_sections=tool_sections())
    given = extras.get("montecarlo", {})
    owned = ("runs", "seed", "compensators", "envelope_runs", "envelope_samples")
    for key in owned:
        if any(o.replace(" ", "").startswith(f"montecarlo.{key}=") for o in args.overrides):
            raise ScenarioError(
                f"montecarlo.{key}: set by jaxftc compare (use --runs, --seed, --estimators)"
            )
    # A `jaxftc scenario` file lists them all: compare sets them itself and ignores the file's.
    given = {k: v for k, v in given.items() if k not in owned}
    table = dict(extras.get("compare", {}))
    for key, value in (
        ("plants", args.plant),
        ("estimators", args.estimators),
        ("tune_steps", args.tune_steps),
        ("batch", args.batch),
        ("runs", args.runs),
        ("seed", args.seed),
        ("objective", args.objective),
    ):
        if value is not None:
            table[key] = value
    given_plant = bool(args.config) or any(o.startswith("plant.kind") for o in args.overrides)
    default_plants = (scenario.plant.kind,) if given_plant else plants.names()
    cfg = from_table(table, default_plants)
    scenarios, mc_tables = {}, {}
    dtype = args.dtype or (None if _sets_dtype(args) else "float32")
    for plant in cfg.plants:
        own = plant == scenario.plant.kind
        s = scenario if own else default_scenario(plant)
        if dtype is not None:
            s = s.with_overrides({"simulation.dtype": dtype})
        scenarios[plant] = s
        mc_tables[plant] = dict(given) if own else {}
    # Validate every plant's Monte Carlo table and tuning box now, before anything compiles.
    import montecarlo
    import tuning

    from .run import base_scenario, tuned_gains

    if given and scenario.plant.kind not in cfg.plants:
        raise ScenarioError(
            f"[montecarlo] applies to the scenario's plant {scenario.plant.kind!r}, which is not "
            f"compared (plants: {', '.join(cfg.plants)}); set plant.kind or --plant"
        )
    for plant in cfg.plants:
        mc_scenario, dist = montecarlo.monte_carlo_scenario(scenarios[plant], mc_tables[plant])
        base = base_scenario(mc_scenario)
        model = base.plant_model
        nominal = model.params(base.nominal)
        for kind in cfg.estimators:
            if kind in estimators.names():
                estimators.check_channel(kind, model, nominal)
            tuning.resolve(base, tuned_gains(kind, base), None, cfg.bound_factor, dist)
    directory = args.resume or args.out or DEFAULT_OUT
    tables = {k: v for k, v in extras.items()}
    if args.config:
        tables["config_file"] = str(args.config)
    tables["overrides"] = list(args.overrides)
    if args.dtype:
        tables["dtype"] = args.dtype
    return cfg, scenarios, mc_tables, directory, bool(args.resume), tables


def _sets_dtype(args) -> bool:
    """Whether ``--config`` or ``--set`` chose ``simulation.dtype``."""
    if any(o.replace(" ", "").startswith("simulation.dtype=") for o in args.overrides):
        return True
    if args.config:
        import tomllib

        try:
            data = tomllib.loads(Path(args.config).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            return False  # load_scenario_args has already refused an unreadable file
        return "dtype" in (data.get("simulation") or {})
    return False


def worker_argv(args, directory: str, worker: int) -> list[str]:
    """The command line of local process ``worker``: this comparison, in ``directory``."""
    argv = [sys.executable, "-m", "tuning.compare"]
    if args.config:
        argv += ["--config", str(args.config)]
    for o in args.overrides:
        argv += ["--set", o]
    for plant in args.plant or ():
        argv += ["--plant", plant]
    for flag, value in (
        ("--estimators", args.estimators),
        ("--tune-steps", args.tune_steps),
        ("--batch", args.batch),
        ("--runs", args.runs),
        ("--seed", args.seed),
        ("--objective", args.objective),
        ("--dtype", args.dtype),
    ):
        if value is not None:
            argv += [flag, str(value)]
    return argv + ["--resume", str(directory), "--no-progress", "--worker", str(worker)]


def command(args) -> int:
    """Validate, then run. By default the jobs are shared by one pinned process per usable
    core (:mod:`jaxftc.cli.layout`; this one is the first and writes the leaderboard): started
    here, each claims whole jobs (a tuning, a Monte Carlo) through files in ``DIR/claims``."""
    if args.worker is not None:
        layout.pin_worker()
        processes = 1
    else:
        layout.check_count("--local-processes", args.local_processes)
        processes = layout.choose(args.local_processes)
        if processes > 1:
            layout.pin_first()  # before resolve starts JAX: one device, on the first core
    try:
        return _command(args, processes)
    finally:
        layout.unpin()  # a caller of main() gets its cores back


def _command(args, processes: int) -> int:
    cfg, scenarios, mc_tables, directory, resume, tables = resolve(args)
    out = output_directory(directory, "--resume" if resume else "--out")
    dtypes = {s.simulation.dtype for s in scenarios.values()}
    for d in dtypes:
        enable_dtype(d)
    if args.worker is not None:
        from .run import claim, work

        claim(Path(out), cfg, tables, resume=True)
        work(cfg, scenarios, mc_tables, out, args.worker, check=layout.stop_if_parent_gone)
        return 0
    from .run import compare

    def start_others(n: int):
        return layout.LocalProcesses(lambda i: worker_argv(args, out, i), n)

    # The same command line continues (a rerun finds this comparison in its directory).
    note = f"finished jobs and saved steps kept in {out}; the same command continues"
    with SafeInterrupts("compare", note=note, announce_after=2.0) as interrupts:
        board = compare(
            cfg,
            scenarios,
            mc_tables,
            out,
            resume=resume,
            progress=not args.no_progress,
            tables=tables,
            processes=processes,
            start_others=start_others if processes > 1 else None,
            check_interrupt=interrupts.check,
        )
    if args.json:
        print(Path(out, "leaderboard.json").read_text(), end="")
    else:
        for plant in board["plants"]:
            unit = scenarios[plant].plant_model.output_unit
            print(summary_line(board, plant, unit), file=sys.stderr)
        print(f"leaderboard -> {Path(out, 'leaderboard.md')}", file=sys.stderr)
    return 0


def summary_line(board: dict, plant: str, unit: str) -> str:
    """``plant``'s line of the summary: the best buildable estimator (the oracle, the true
    friction, is a bound, not a choice), its mean tracking RMSE in ``unit``, and the tunings
    that did not converge."""
    from jaxftc import estimators

    rows = board["plants"][plant]
    buildable = [r for r in rows if r["estimator"] in estimators.buildable()]
    best = buildable[0] if buildable else rows[0]
    stopped = [r for r in rows if r.get("tuning") and not r["tuning"]["converged"]]
    line = (
        f"{plant}: best tracking of the buildable estimators {best['estimator']} "
        f"({best['gains']} gains) {best['tracking_rmse']['mean']:.4g} {unit}"
    )
    if stopped:
        budget = [r for r in stopped if r["tuning"]["steps_taken"] >= r["tuning"]["steps"]]
        line += (
            f"; {len(stopped)} of {sum(bool(r.get('tuning')) for r in rows)} tunings not "
            f"converged ({', '.join(r['estimator'] for r in stopped)}"
            + (
                f": stopped at the {budget[0]['tuning']['steps']}-step budget, see --tune-steps"
                if len(budget) == len(stopped)
                else "; see leaderboard.md"
            )
            + ")"
        )
    return line


def main(argv=None) -> int:
    def parse_and_run(argv):
        parser = ArgumentParser(prog="python -m tuning.compare", description=__doc__)
        add_arguments(parser)
        return command(parser.parse_args(argv))

    return run_cli(parse_and_run, argv, final=argv is None)


__all__ = ["add_parser", "command", "main", "summary_line"]
