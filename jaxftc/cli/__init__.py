"""The commands built on the jaxftc library, and the ``jaxftc`` console script.

The library (:mod:`jaxftc`) simulates and designs; this package is the layer above it that the
commands share: the parser, exit codes and one-line errors (:mod:`~jaxftc.cli.commandline`),
Ctrl-C (:mod:`~jaxftc.cli.interrupts`), the local process layout (:mod:`~jaxftc.cli.layout`),
the record written next to every output (:mod:`~jaxftc.cli.provenance`), ``jaxftc reproduce``
(:mod:`~jaxftc.cli.reproduce`) and the figures (:mod:`~jaxftc.cli.plots`, drawn with
matplotlib's Agg backend). Importing it in a command's own process makes a Ctrl-C during the
imports one line and exit code 130 (:func:`~jaxftc.cli.interrupts.quit_while_importing`); a
program that imports it keeps its own SIGINT handling.

Subcommands of jaxftc itself: ``simulate``, ``reproduce``, ``scenario``, ``export``. Tools
built on jaxftc (``montecarlo``, ``tune``, ``compare``) add theirs through the
``jaxftc.commands`` entry-point group: each entry point names a function
``add_parser(subparsers)`` that adds a subparser and sets ``func(args) -> int`` as its default.
The scenario sections a tool owns (tables of the same TOML that jaxftc does not read, like
``[montecarlo]``) are the attribute ``sections`` of that function, a tuple of names:
``simulate`` and ``reproduce`` accept and ignore them, so one file serves every command. Their
default tables are the attribute ``defaults`` of that function,
``defaults(plant) -> {section: {key: value}}``, which ``jaxftc scenario`` prints after jaxftc's
own (and ``reads``, a tuple, names a section of another tool that a tool also reads). jaxftc
never imports those packages directly (:func:`~jaxftc.cli.commandline.tool_commands`,
:func:`~jaxftc.cli.commandline.tool_sections`, :func:`~jaxftc.cli.commandline.tool_defaults`).

Exit codes (the same for every command, tools included: :mod:`jaxftc.cli.commandline`):

==== =========================================================================================
0    done
2    bad input: an option, a scenario value, ``--config`` not a readable file, ``--out`` not a
     writable directory, or a run whose recorded trajectory would not fit in the available
     memory. One line on stderr (naming the field or option), before anything is compiled.
3    a run failed: it went non-finite, or a state passed its divergence limit
     (``simulation.state_limit``; where that is ``inf``, the plant's own ``divergence_limits``,
     which the Monte Carlo uses: cart-pole 5 m and 1 rad): ``simulate``'s run, one of
     ``reproduce``'s recorded runs or seed sweep, a ``tune`` training run at the starting
     values or a run of its final evaluation. One line says which, when and where; the
     outputs are written (``summary.json``, ``metrics.json``, ``tuned.json`` have
     ``failure``).
130  interrupted (Ctrl-C, at any moment, the imports included): one line, and the process ends
     at once; ``montecarlo`` first finishes the chunk or output file it is on (a second Ctrl-C
     quits now), keeps every saved chunk, and ``--resume DIR`` completes the run; ``tune``
     first finishes the step or grid point it is on, keeps its checkpoint, and ``--resume
     DIR`` completes the run as it would have ended uninterrupted.
==== =========================================================================================
"""

from __future__ import annotations

from . import interrupts as _interrupts

# First: from here on a Ctrl-C while the command's modules import (JAX's take seconds) is one
# line and exit code 130.
_interrupts.quit_while_importing()

import argparse
import json
import sys
import time
from importlib import metadata

from jaxftc.fields import printable

from .commandline import (
    EXIT_FAILED,
    ArgumentParser,
    add_scenario_options,
    check_memory,
    enable_dtype,
    load_scenario_args,
    output_directory,
    run,
    toml_table,
    tool_commands,
    tool_defaults,
    tool_entries,
    tool_sections,
    trajectory_bytes,
)


def _cmd_scenario(args) -> int:
    from jaxftc import plants
    from jaxftc.scenario import ScenarioError

    if args.plant not in plants.names():
        raise ScenarioError(
            f"--plant {printable(args.plant)!r}: unknown plant (valid: {', '.join(plants.names())})"
        )
    sys.stdout.write(scenario_text(args.plant))
    return 0


def scenario_text(plant: str) -> str:
    """What ``jaxftc scenario --plant PLANT`` prints: ``plant``'s default scenario (jaxftc's
    tables), then the default tables of the installed tools' sections
    (:func:`~jaxftc.cli.commandline.tool_defaults`), each after a comment line naming the commands
    that read it. Every command reads the whole file (``--config``)."""
    from jaxftc.scenario import default

    tools = tool_defaults(plant)
    names = ["simulate", "reproduce", *(name for name, _ in tool_entries(warn=False))]
    parts = [
        f"# The {plant} scenario: read by every command "
        f"({', '.join(f'jaxftc {n}' for n in names)}).\n",
        default(plant).to_toml().rstrip("\n") + "\n\n",
    ]
    for section, table, readers in tools:
        who = [f"jaxftc {r}" for r in readers]
        who = who[0] if len(who) == 1 else ", ".join(who[:-1]) + " and " + who[-1]
        parts.append(f"# [{section}]: read by {who} (the other commands ignore it)\n")
        if any(v is None for v in table.values()):
            parts.append(
                f"# (a key commented out follows other settings: see jaxftc {readers[0]} --help)\n"
            )
        parts.append(toml_table(section, table) + "\n")
    return "".join(parts)


SIMULATE_FILES = ("trajectory.npz", "summary.json", "trajectory.png")
"""The files ``jaxftc simulate`` writes in its ``--out``."""


def _cmd_simulate(args) -> int:
    scenario, _ = load_scenario_args(args, tool_sections())
    check_memory(
        trajectory_bytes(scenario),
        f"the recorded trajectory ({scenario.n_steps:.3g} samples)",
        "lower simulation.duration or raise simulation.sample_time",
    )
    out = output_directory(args.out, "--out", files=SIMULATE_FILES)
    enable_dtype(scenario.simulation.dtype)

    import jax
    import numpy as np

    from jaxftc import run_failure
    from jaxftc.rollout import build, rollout

    from . import plots
    from .provenance import record, write_json

    loop = build(scenario)
    key = jax.random.key(scenario.simulation.seed)
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(loop, key).compile()  # compile time reported apart
    t1 = time.perf_counter()
    traj, metrics = jax.block_until_ready(compiled(loop, key))
    t2 = time.perf_counter()
    traj = jax.tree.map(np.asarray, traj)
    failure = run_failure(traj, metrics, scenario)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "trajectory.npz", **traj._asdict())
    summary = record(
        scenario,
        seed=scenario.simulation.seed,
        metrics={k: np.asarray(v).item() for k, v in metrics._asdict().items()},
        metrics_window_s=list(scenario.window),
        plant={
            "kind": scenario.plant.kind,
            "states": [f"{st.name} [{st.unit}]" for st in scenario.plant_model.states],
        },
        controller_gain=np.asarray(loop.params.gain).tolist(),
        controller_gain_source="controller.gain" if scenario.controller.gain else "LQR",
        estimator_gains={
            name: {k: float(v) for k, v in gains._asdict().items()}
            for name, gains in loop.params.estimators.items()
        },
        compile_s=t1 - t0,
        run_s=t2 - t1,
        failure=failure,
    )
    write_json(out / "summary.json", summary)
    plots.trajectory(traj, scenario, out / "trajectory.png")
    m = summary["metrics"]
    if args.json:
        print(json.dumps(json.loads((out / "summary.json").read_text()), indent=2))
    if failure is not None:
        hint = (
            "; LuGre is stiff: raise simulation.substeps"
            if scenario.friction.model == "lugre"
            else ""
        )
        print(f"jaxftc: failed: {failure['text']}{hint} (outputs in {out})", file=sys.stderr)
        return EXIT_FAILED
    if not args.json:
        plant = scenario.plant_model
        print(
            f"{plant.name}: tracking RMSE {m['tracking_rmse']:.4g} {plant.output_unit}, "
            f"friction-estimate RMSE {m['friction_estimate_rmse']:.4g} {plant.input_unit}, "
            f"max |{plant.excursion_name}| {m['max_abs_excursion']:.3g} {plant.excursion_unit} "
            f"over t in [{scenario.window[0]:g}, {scenario.window[1]:g}) s -> {out}",
            file=sys.stderr,
        )
    return 0


def _cmd_reproduce(args) -> int:
    from .reproduce import main as reproduce_main

    return reproduce_main(args)


def _cmd_export(args) -> int:
    from jaxftc import estimators
    from jaxftc.scenario import ScenarioError

    scenario, _ = load_scenario_args(args, tool_sections())
    kind, plant = args.estimator, scenario.plant_model
    linear = ("eso", "dob", "kalman")
    if kind not in estimators.kinds() or not estimators.get(kind).buildable or kind == "none":
        valid = linear if args.format == "control" else estimators.buildable()
        what = {
            "oracle": "the true friction, which no controller can read",
            "none": ("no compensation, nothing to export"),
        }.get(kind, "unknown")
        raise ScenarioError(
            f"--estimator {printable(kind)!r}: {what} (exportable: {', '.join(valid)})"
        )
    if args.format == "control" and kind not in linear:
        raise ScenarioError(
            f"--estimator {kind!r}: not linear, --format control exports "
            f"{', '.join(linear)} (use --format c)"
        )
    if args.format == "c":
        files = (
            f"jaxftc_{kind}.h",
            f"jaxftc_{kind}.c",
            f"jaxftc_{plant.name}_channel.h",
            f"jaxftc_{plant.name}_channel.c",
            "golden.csv",
            f"test_{kind}.c",
        )
    else:
        files = (f"{kind}.npz", "closed_loop.npz", "loop_gain.npz")
    out = output_directory(args.out, "--out", files=files)
    enable_dtype("float64")

    import jax.numpy as jnp

    from jaxftc import export
    from jaxftc.rollout import build

    loop = build(scenario, jnp.float64)
    try:
        export.check(loop, kind, args.format)
    except export.ExportError as e:
        raise ScenarioError(f"--{e}") from None
    if args.format == "c":
        _, record = export.write_c(loop, kind, out, args.dtype)
        sources = f"test_{kind}.c jaxftc_{kind}.c jaxftc_{plant.name}_channel.c"
        print(
            f"{kind} ({args.dtype}) for {plant.name}, T = {float(loop.params.sample_time):g} s, "
            f"golden vectors of {len(record.time)} samples -> {out} "
            f"(check: cc -std=c99 -O2 {sources} -lm -o test_{kind} && ./test_{kind})",
            file=sys.stderr,
        )
    else:
        export.write_control(loop, kind, out)
        print(
            f"{kind} for {plant.name}: discrete state space (inputs y, M2; output F_hat; "
            f"dt = {float(loop.params.sample_time):g} s) and the linearised loop -> {out}",
            file=sys.stderr,
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    from jaxftc import plants
    from jaxftc.scenario import DEFAULT_PLANT

    parser = ArgumentParser(
        prog="jaxftc",
        description="Friction compensation as active fault-tolerant control (NLGA filter + LQR), "
        "for the cart-pole, a two-mass servo drive, the EMPS linear axis or your own plant.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

    p = sub.add_parser("simulate", help="run one scenario; write trajectory, summary and plot")
    add_scenario_options(p)
    p.add_argument("--out", default="out/simulate", metavar="DIR", help="output directory")
    p.add_argument("--json", action="store_true", help="print the summary on stdout")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("reproduce", help="the paper's Figs. 3-6 and a metrics table")
    add_scenario_options(p)
    p.add_argument("--out", default="out/reproduce", metavar="DIR", help="output directory")
    p.add_argument(
        "--seeds",
        type=int,
        default=32,
        metavar="N",
        help="seeds of the robustness sweep of the claims",
    )
    p.add_argument("--json", action="store_true", help="print the metrics on stdout")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("scenario", help="print a plant's complete default scenario as TOML")
    p.add_argument(
        "--plant",
        default=DEFAULT_PLANT,
        metavar="NAME",
        help=f"plant: {', '.join(plants.names())} (or one registered from Python)",
    )
    p.set_defaults(func=_cmd_scenario)

    p = sub.add_parser(
        "export",
        help="an estimator with the scenario's gains as C code or python-control systems",
        description="Write an estimator with the scenario's (tuned) gains for the controller "
        "that runs the machine: C99 code (a state struct, a const parameter struct, init, "
        "estimate, update; the plant's channel y, M1, M2; golden vectors from a closed-loop "
        "run and a test program), or a linear estimator and the linearised loop as "
        "state-space matrices (NPZ: A, B, C, D, dt, names).",
    )
    add_scenario_options(p)
    p.add_argument(
        "--estimator",
        required=True,
        metavar="KIND",
        help="the estimator: nlga, model, eso, dob, kalman, super_twisting (or one registered "
        "from Python); required, no default",
    )
    p.add_argument(
        "--format",
        default="c",
        choices=("c", "control"),
        help="c: C99 code and golden vectors; control: discrete state space of a linear "
        "estimator (eso, dob, kalman) and the linearised closed loop, as NPZ",
    )
    p.add_argument(
        "--dtype",
        default="float64",
        choices=("float64", "float32"),
        help="floating type of the C code (double or float); the golden vectors are float64",
    )
    p.add_argument("--out", default="out/export", metavar="DIR", help="output directory")
    p.set_defaults(func=_cmd_export)

    for add in tool_commands():
        add(sub)
    return parser


def _version() -> str:
    try:
        return metadata.version("jaxftc")
    except metadata.PackageNotFoundError:
        return "unknown"


def main(argv=None) -> int:
    """The ``jaxftc`` command; ``argv`` default: the command line (this process is then the
    command: see :func:`~jaxftc.cli.commandline.run`'s ``final``). Returns the exit code."""

    def command(argv):
        args = build_parser().parse_args(argv)
        return args.func(args)

    return run(command, argv, final=argv is None)
