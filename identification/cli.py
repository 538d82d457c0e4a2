"""``jaxftc identify`` (and ``python -m identification``): plant and friction parameters from a
recorded run.

RECORD is a CSV (a header row of column names), an NPZ (named arrays) or an EMPS ``.mat`` file
(``t``, ``qm``, ``qg``, ``vir``, ``gtau``, ``kp``, ``kv``: the published layout of the EMPS
benchmark); the record options name its columns (also settable in the scenario's ``[record]``
table: ``--set record.output=q``). Without RECORD, the scenario's ``record.file`` is read.

The scenario (``--config``, ``--set``; default: the linear axis's) gives the plant, its friction
model, the controller the record ran under (``controller.gain`` or its LQR design) and the
starting values. A record with a reference is fitted in closed loop (the controller follows the
recorded reference), one without in open loop (the plant is driven by the recorded input).

Writes in ``--out``: ``identified.json`` (per parameter the value, its standard error and the
correlation matrix; the fit's error on the record and on ``--validate``; the method, starts,
iterations and wall time; the provenance), ``identified.toml`` (the scenario with the identified
values: ``--config`` of every command), ``replay.toml`` (the same following the record:
``jaxftc simulate --config DIR/replay.toml`` replays it), ``output.png`` (measured against
simulated output, and the residual) and ``friction.png`` (the identified friction curve over the
record's velocities, with the inverse-dynamic points behind it). Bad input is one line on
stderr and exit code 2; Ctrl-C stops after the iteration it is on, writes the best parameters
so far and exits with 130.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxftc.cli import provenance
from jaxftc.cli.commandline import (
    ArgumentParser,
    SafeInterrupts,
    add_scenario_options,
    enable_dtype,
    input_file,
    output_directory,
    parse_bounds,
    run,
)
from jaxftc.fields import ScenarioError

FILES = ("identified.json", "identified.toml", "replay.toml", "output.png", "friction.png")
"""The files ``jaxftc identify`` writes in its ``--out``."""
DEFAULT_OUT = "out/identify"
DEFAULT_PLANT = "linear_axis"


def add_identify_options(parser: argparse.ArgumentParser) -> None:
    """The options of ``jaxftc identify``."""
    from identification import DEFAULT_SMOOTHING, METHODS

    a = parser.add_argument
    a("record", nargs="?", metavar="RECORD", help="the recorded run (default: record.file)")
    add_scenario_options(parser)
    a(
        "--plant",
        metavar="NAME",
        help=f"plant of the default scenario when no --config is given (default: {DEFAULT_PLANT})",
    )
    g = parser.add_argument_group("record (also the scenario's [record] table)")
    g.add_argument(
        "--format", metavar="F", help="auto, csv, npz or emps (default: auto, by suffix)"
    )
    g.add_argument("--time", metavar="COL", help="column of the sample times, s (default: t)")
    g.add_argument("--output", metavar="COL", help="column of the measured output (default: y)")
    g.add_argument("--input", metavar="COL", help="column of the applied input (default: u)")
    g.add_argument("--reference", metavar="COL", help="column of the reference (default: r)")
    g.add_argument(
        "--input-gain", type=float, metavar="G", help="input = G * column, e.g. N/V (default: 1)"
    )
    g.add_argument("--start", type=float, metavar="S", help="keep the record from S s (default: 0)")
    g.add_argument("--stop", type=float, metavar="S", help="keep it until S s (default: its end)")
    g = parser.add_argument_group("fit")
    g.add_argument(
        "--method",
        choices=METHODS,
        default="output_error",
        help="output_error: fit the simulated loop's output; idim: inverse dynamic model by "
        "least squares",
    )
    g.add_argument(
        "--params",
        metavar="P1,P2",
        help="fitted parameters by scenario name (default: the plant's parameters, its friction "
        "model's static coefficients and friction.offset)",
    )
    g.add_argument(
        "--bound",
        action="append",
        default=[],
        metavar="NAME=LOW,HIGH",
        help="bounds of one parameter (repeatable; default: value/10 .. value*10 for positive "
        "ones, none for an offset)",
    )
    g.add_argument(
        "--starts", type=int, default=4, metavar="N", help="starting points, solved together"
    )
    g.add_argument(
        "--max-steps", type=int, default=50, metavar="N", help="Levenberg-Marquardt steps"
    )
    g.add_argument(
        "--smoothing",
        type=float,
        metavar="EPS",
        help=f"friction sign(v) -> tanh(v/EPS) during the fit, sliding-velocity unit (default: "
        f"{DEFAULT_SMOOTHING:g}, raised where RK4 at the record's sample time needs it)",
    )
    g.add_argument(
        "--bootstrap",
        type=int,
        default=32,
        metavar="B",
        help="replicates of the parametric bootstrap of the standard errors, simulated with the "
        "scenario's noise.state_std (0: the Newey-West sandwich)",
    )
    g.add_argument(
        "--seed", type=int, default=0, metavar="S", help="seed of the random starts and bootstrap"
    )
    g.add_argument(
        "--validate",
        metavar="FILE",
        help="a second record to report the fit on, same columns (default: none)",
    )
    g = parser.add_argument_group("idim (also used for the friction figure's points)")
    g.add_argument("--cutoff", type=float, default=100.0, metavar="HZ", help="low-pass cutoff")
    g.add_argument("--order", type=int, default=4, metavar="N", help="Butterworth order")
    g.add_argument("--decimate", type=int, default=10, metavar="N", help="keep every N-th row")
    a("--out", default=DEFAULT_OUT, metavar="DIR", help="output directory")
    a("--json", action="store_true", help="print identified.json on stdout")
    a("--quiet", action="store_true", help="no progress lines on stderr")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``identify`` subcommand (the ``jaxftc.commands`` entry point)."""
    p = subparsers.add_parser(
        "identify",
        help="identify plant and friction parameters from a recorded run",
        description=__doc__,
    )
    add_identify_options(p)
    p.set_defaults(func=cmd_identify)
    return p


_RECORD_OPTIONS = ("format", "time", "output", "input", "reference", "input_gain", "start", "stop")


def _scenario(args):
    from jaxftc.cli.commandline import load_scenario_args, tool_sections

    if args.config is not None and args.plant is not None:
        raise ScenarioError("--plant: give either --config or --plant (the config names its plant)")
    overrides = list(args.overrides)
    if args.config is None:
        overrides.insert(0, f"plant.kind={args.plant or DEFAULT_PLANT}")
    for name in _RECORD_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            text = json.dumps(value) if isinstance(value, str) else repr(value)
            overrides.append(f"record.{name}={text}")
    if args.record is not None:
        path = input_file(args.record, "RECORD")
        overrides.append(f"record.file={json.dumps(str(path))}")
    args = argparse.Namespace(**{**vars(args), "overrides": overrides})
    scenario, _ = load_scenario_args(args, tool_sections())
    if scenario.record.file is None:
        raise ScenarioError("RECORD: no record given (name the file, or set record.file)")
    record = scenario.record.load()
    if set(EMPS_LOOP) <= set(record.meta) and scenario.plant.kind == "linear_axis":
        # The published EMPS files carry the loop they ran in; the user's --set still wins.
        args.overrides[:0] = emps_loop(record.meta)
        scenario, _ = load_scenario_args(args, tool_sections())
    return scenario


EMPS_LOOP = ("gtau", "kp", "kv")
"""The scalars of an EMPS file that give its loop."""


def emps_loop(meta: dict) -> list[str]:
    """The scenario overrides of the loop an EMPS record ran in: the P-P cascade
    ``vir = kv (kp (qg - qm) - dqm/dt)`` as the state feedback ``u = -K (x - x_ref)`` with
    ``K = gtau kv [kp, 1]`` (no velocity feedforward), the drive's +-10 V saturation."""
    from jaxftc.plants.linear_axis import VOLTAGE_LIMIT

    gtau, kp, kv = (float(meta[k]) for k in EMPS_LOOP)
    return [
        f"controller.gain=[{gtau * kv * kp!r}, {gtau * kv!r}]",
        f"controller.max_input={abs(gtau) * VOLTAGE_LIMIT!r}",
        "reference.feedforward=false",
    ]


def cmd_identify(args) -> int:
    import dataclasses

    out = output_directory(args.out, "--out", files=FILES)
    scenario = _scenario(args)
    record = scenario.record.load()
    validate = None
    if args.validate is not None:
        section = dataclasses.replace(
            scenario.record, file=str(input_file(args.validate, "--validate")), start=0.0, stop=None
        )
        validate = section.load()
    params = None
    if args.params is not None:
        params = [p.strip() for p in args.params.split(",") if p.strip()]
        if not params:
            raise ScenarioError(f"--params {args.params!r}: name at least one parameter")
    bounds = parse_bounds(args.bound)
    enable_dtype(scenario.simulation.dtype)

    import identification

    from . import plots

    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    note = f"the best parameters so far are in {out}"
    with SafeInterrupts("identify", note=note) as interrupts:
        result = identification.identify(
            record,
            scenario,
            params,
            method=args.method,
            bounds=bounds,
            starts=args.starts,
            max_steps=args.max_steps,
            smoothing=args.smoothing,
            seed=args.seed,
            bootstrap=args.bootstrap,
            validate=validate,
            idim_options={"cutoff": args.cutoff, "order": args.order, "decimate": args.decimate},
            log=log,
            check_interrupt=interrupts.check,
        )
        write(result, scenario, record, out)
        plots.output_figure(result, record, out / "output.png")
        plots.friction_figure(result, record, out / "friction.png")
        if result.fit is not None and result.fit.interrupted:
            raise KeyboardInterrupt
    if args.json:
        print(json.dumps(json.loads((out / "identified.json").read_text()), indent=2))
    else:
        unit = scenario.plant_model.output_unit
        text = ", ".join(
            f"{n} = {v:.6g} +- {e:.2g}"
            for n, v, e in zip(result.names, result.values, result.std_errors, strict=True)
        )
        print(
            f"identified ({result.method}) {text}; output error {result.rmse:.3g} {unit} "
            f"({result.relative_error:.3g} %) -> {out}",
            file=sys.stderr,
        )
    return 0


def write(result, scenario, record, out: Path) -> None:
    """``identified.json``, ``identified.toml`` and ``replay.toml`` in ``out``."""
    from identification import fit_scenario

    out.mkdir(parents=True, exist_ok=True)
    data = provenance.record(
        result.scenario, seed=result.settings["seed"], identified=result.to_json()
    )
    provenance.write_json(out / "identified.json", data)
    header = (
        f"# Identified from {record.source} by jaxftc identify ({result.method}); "
        "see identified.json for the standard errors.\n"
    )
    provenance.atomic_write_bytes(
        out / "identified.toml", (header + result.scenario.to_toml()).encode()
    )
    replay = result.scenario.with_overrides(
        {
            "reference.kind": "recorded" if record.closed_loop else result.scenario.reference.kind,
            "controller.input": "feedback" if record.closed_loop else "recorded",
            "simulation.duration": record.n * record.sample_time,
            "simulation.sample_time": record.sample_time,
            "compensator.kind": "none",
            "compensator.switch_on": 0.0,
            # as the fit ran it: at rest at the record's first output
            "initial.state": list(fit_scenario(result.scenario, record, None).initial.state),
        }
    )
    provenance.atomic_write_bytes(
        out / "replay.toml",
        (
            "# The identified plant following the record (jaxftc simulate --config).\n"
            + replay.to_toml()
        ).encode(),
    )


def main(argv=None) -> int:
    """``python -m identification [options]`` (the options of ``jaxftc identify``)."""

    def parse_and_run(argv):
        parser = ArgumentParser(prog="python -m identification", description=__doc__)
        add_identify_options(parser)
        return cmd_identify(parser.parse_args(argv))

    return run(parse_and_run, argv, final=argv is None)
