"""``jaxftc tune`` (and ``python -m tuning``): tune the filter gains through the closed loop.

Settings come from the scenario TOML's ``[tuning]`` table, ``--set tuning.key=value`` and the
options below (in increasing precedence). The runs are those of ``jaxftc montecarlo`` for the
same ``[montecarlo]`` table (its distribution *and* its horizon settings: by default 20 s with
the compensation on from 0 s and divergence limits of 1 rad and 5 m; see
:mod:`tuning.setting`), so the tuned gains are tuned for what the Monte Carlo measures;
with ``--no-distribution`` they are the scenario as given, differing only by noise. Bad input is
one line on stderr and exit code 2, before anything is compiled; a run that fails (non-finite
or diverged, at the starting values or in the final evaluation) is one line and exit code 3.

Ctrl-C stops after the optimiser step (or grid point) it is on, with exit code 130: every step
done is kept in ``DIR/checkpoint.json`` (the run's inputs in ``DIR/config.toml``), and
``--resume DIR`` continues it to the result the uninterrupted run would have had.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxftc.cli import provenance
from jaxftc.cli.commandline import (
    EXIT_FAILED,
    ArgumentParser,
    SafeInterrupts,
    add_scenario_options,
    check_memory,
    enable_dtype,
    load_scenario_args,
    output_directory,
    parse_bounds,
    run,
    toml_table,
    tool_sections,
)
from jaxftc.fields import ScenarioError

EXTRA_SECTIONS = ("montecarlo", "tuning")


def add_tune_options(parser: argparse.ArgumentParser) -> None:
    """The options of ``jaxftc tune`` (each also settable as ``--set tuning.<key>=...``)."""
    add_scenario_options(parser)
    a = parser.add_argument
    a(
        "--params",
        metavar="P1,P2",
        help="tuned parameters (default: filter.forgetting_factor,filter.bandwidth)",
    )
    a("--steps", type=int, metavar="N", help="maximum optimiser steps (default: 100)")
    a("--batch", type=int, metavar="B", help="training runs (default: 64)")
    a("--heldout-batch", type=int, metavar="H", help="held-out runs (default: 64)")
    a("--seed", type=int, metavar="S", help="root seed of the training runs (default: 0)")
    a(
        "--heldout-seed",
        type=int,
        metavar="S",
        help="root seed of the held-out runs (default: seed + 1)",
    )
    a("--learning-rate", type=float, metavar="LR", help="peak step in log space (default: 0.1)")
    a(
        "--bound",
        action="append",
        default=[],
        metavar="NAME=LOW,HIGH",
        help="bounds of one parameter (repeatable; default: value/10 .. value*10)",
    )
    a(
        "--objective",
        metavar="SPEC",
        help="friction_estimate (default), tracking, control_effort, compensator_estimate, "
        "or weights 'friction_estimate=1,tracking=10'",
    )
    a(
        "--smoothing",
        type=float,
        metavar="EPS",
        help="training friction tanh(v/EPS), in the sliding-velocity unit (default: vs/20, "
        "raised for RK4 stability: 1e-3 m/s on the cart-pole)",
    )
    a("--grid", type=int, metavar="N", help="check grid points per axis, 0 = none (default: 9)")
    a(
        "--no-distribution",
        action="store_true",
        help="runs differ by noise and disturbance only (no [montecarlo] draws)",
    )
    a("--out", default=None, metavar="DIR", help="output directory (default: out/tune)")
    a(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the interrupted run in DIR from its checkpoint (with its own inputs, "
        "DIR/config.toml, unless options are given: they must be the run's; default: a new run "
        "in --out)",
    )
    a("--json", action="store_true", help="print tuned.json on stdout")
    a("--quiet", action="store_true", help="no progress lines on stderr")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``tune`` subcommand (the ``jaxftc.commands`` entry point)."""
    p = subparsers.add_parser(
        "tune",
        help="tune the filter gains by gradient descent through the closed loop",
        description=__doc__,
    )
    add_tune_options(p)
    p.set_defaults(func=cmd_tune)
    return p


def defaults(plant: str) -> dict:
    """The default ``[tuning]`` table, every key (the same for every plant; ``heldout_seed``
    and ``smoothing`` follow other settings: ``None``)."""
    from dataclasses import fields

    from .config import TuningConfig

    d = TuningConfig().to_dict()
    return {"tuning": {f.name: d.get(f.name) for f in fields(TuningConfig)}}


# The scenario table it owns (see jaxftc.cli), its defaults (`jaxftc scenario`), and the table
# of another tool it reads too ([montecarlo]: the runs it tunes over).
add_parser.sections = ("tuning",)
add_parser.defaults = defaults
add_parser.reads = ("montecarlo",)


def _option_table(args) -> dict:
    table = {}
    simple = {
        "params": args.params,
        "steps": args.steps,
        "batch": args.batch,
        "heldout_batch": args.heldout_batch,
        "seed": args.seed,
        "heldout_seed": args.heldout_seed,
        "learning_rate": args.learning_rate,
        "objective": args.objective,
        "smoothing": args.smoothing,
        "grid": args.grid,
    }
    table.update({k: v for k, v in simple.items() if v is not None})
    if args.no_distribution:
        table["distribution"] = False
    bounds = parse_bounds(args.bound)
    if bounds:
        table["bounds"] = bounds
    return table


GRADIENT_VALUES_PER_SAMPLE = {True: 20, False: 200}
"""Values the backward pass keeps per run and sample, with and without rematerialisation
(``benchmarks/tuning_memory.py``: XLA temporaries of 164 MiB and 1956 MiB at 64 runs of 20000
float64 samples, i.e. about 17 and 200)."""


def gradient_bytes(scenario, config) -> int:
    """Estimated memory of one gradient of the training objective (bytes)."""
    itemsize = 8 if scenario.simulation.dtype == "float64" else 4
    per_sample = GRADIENT_VALUES_PER_SAMPLE[bool(config.remat)] * itemsize
    return config.batch * scenario.n_steps * per_sample


DEFAULT_OUT = "out/tune"
FILES = (
    "tuned.json",
    "tuned.toml",
    "loss_curve.png",
    "landscape.png",
    "checkpoint.json",
    "config.toml",
)
"""The files ``jaxftc tune`` writes in its ``--out``."""
INPUTS = "config.toml"
"""The run's inputs in its output directory (scenario, ``[montecarlo]``, ``[tuning]``): what
``--resume DIR`` reads when no other option is given, and a ``--config`` for any command
(the same name as :data:`tuning.run.INPUTS`, which writes it)."""


def _resume_inputs(args) -> None:
    """With ``--resume DIR``: the output directory is DIR and, when no option says what to
    run, the inputs are the run's own (``DIR/config.toml``)."""
    if args.resume is None:
        return
    if args.resume == "":
        raise ScenarioError("--resume '': an empty path (name a directory)")
    if args.out is not None and args.out != args.resume:
        raise ScenarioError(f"--out {args.out!r} and --resume {args.resume!r}: give one directory")
    args.out = args.resume
    if args.config or args.overrides or _option_table(args):
        return  # they must be the run's (tuning.run.read_checkpoint checks it)
    stored = Path(args.resume) / INPUTS
    if not stored.is_file():
        raise ScenarioError(f"--resume {args.resume!r}: no tuning run there (no {INPUTS})")
    args.config = str(stored)


def inputs_toml(scenario, montecarlo_table, config) -> str:
    """The run's inputs as one TOML file (:data:`INPUTS`) that ``--config`` reads back."""
    parts = [
        "# The inputs of this `jaxftc tune` run (`jaxftc tune --resume DIR` reads them).\n",
        scenario.to_toml(comments=False).rstrip("\n") + "\n\n",
    ]
    if montecarlo_table is not None:
        parts.append(toml_table("montecarlo", dict(montecarlo_table)) + "\n")
    parts.append(toml_table("tuning", config.to_dict()))
    return "".join(parts)


def cmd_tune(args) -> int:
    """Validate everything, then tune; returns the exit code (Ctrl-C: the checkpoint of the
    steps done is kept, exit 130, and ``--resume DIR`` continues)."""
    from .config import TuningConfig

    _resume_inputs(args)
    sections = tuple(dict.fromkeys((*EXTRA_SECTIONS, *tool_sections())))  # every tool's table
    scenario, extras = load_scenario_args(args, sections)
    table = dict(extras.get("tuning", {}))
    options = _option_table(args)
    if "bounds" in options and isinstance(table.get("bounds"), dict):
        options["bounds"] = {**table["bounds"], **options["bounds"]}
    table.update(options)
    config = TuningConfig.from_table(table)
    enable_dtype(scenario.simulation.dtype)

    from .run import CHECKPOINT, TuningFailed, identity, read_checkpoint, tune
    from .setting import monte_carlo_setting

    run_scenario, dist = scenario, None
    if config.distribution:
        run_scenario, dist = monte_carlo_setting(scenario, extras.get("montecarlo"))
    check_memory(
        gradient_bytes(run_scenario, config),
        f"the gradient through {config.batch} training runs of {run_scenario.n_steps:.3g} samples",
        "lower --batch or the horizon ("
        + ("montecarlo.duration" if config.distribution else "simulation.duration")
        + ")",
    )
    if config.grid:
        points = config.grid ** min(2, len(config.params))
        check_memory(8 * points, f"the check grid ({points:.3g} points)", "lower --grid")
    out_text = DEFAULT_OUT if args.out is None else args.out
    out = output_directory(out_text, "--resume" if args.resume else "--out", files=FILES)
    if args.resume:  # refused now, before anything is compiled, when it is another run
        ident = identity(run_scenario, config, dist, scenario)
        read_checkpoint(out, ident, where=f"--resume {out_text!r}")
    record = provenance.record(run_scenario, seed=config.seed)
    inputs = inputs_toml(scenario, extras.get("montecarlo"), config)
    note = f"saved: {out / CHECKPOINT}; jaxftc tune --resume {out} continues"
    try:
        with SafeInterrupts("tune", note=note, announce_after=2.0) as interrupts:
            report = tune(
                run_scenario,
                config,
                dist,
                out,
                log=None if args.quiet else (lambda ln: print(ln, file=sys.stderr, flush=True)),
                record=record,
                output_scenario=scenario,
                resume=bool(args.resume),
                check_interrupt=interrupts.check,
                inputs=None if args.resume else inputs,
            )
    except TuningFailed as e:  # the runs failed at the starting values: nothing to tune
        if args.json:
            print(json.dumps(json.loads((out / "tuned.json").read_text()), indent=2))
        print(f"jaxftc: failed: {e} (outputs in {out})", file=sys.stderr)
        return EXIT_FAILED
    if args.json:
        print(json.dumps(json.loads((out / "tuned.json").read_text()), indent=2))
    if report["failure"] is not None:
        print(f"jaxftc: failed: {report['failure']['text']} (outputs in {out})", file=sys.stderr)
        return EXIT_FAILED
    if not args.json:
        h = report["evaluation"]["heldout_exact"]
        print(
            "tuned "
            + ", ".join(f"{k} = {v:.5g}" for k, v in report["tuned"].items())
            + f"; held-out friction-estimate RMS {h['initial']['friction_estimate_rms']:.4g}"
            f" -> {h['tuned']['friction_estimate_rms']:.4g} {scenario.plant_model.input_unit}"
            f" ({h['friction_estimate_rms_reduction_percent']:.1f} % lower) -> {out}",
            file=sys.stderr,
        )
    return 0


def main(argv=None) -> int:
    """``python -m tuning [options]`` (the options of ``jaxftc tune``)."""

    def parse_and_run(argv):
        parser = ArgumentParser(prog="python -m tuning", description=__doc__)
        add_tune_options(parser)
        return cmd_tune(parser.parse_args(argv))

    return run(parse_and_run, argv, final=argv is None)
