"""The ``jaxftc`` console script.

Subcommands of jaxftc itself: ``simulate``, ``reproduce``, ``scenario``. Tools built on jaxftc
(``montecarlo``, ``tuning``) add theirs through the ``jaxftc.commands`` entry-point group: each
entry point names a function ``add_parser(subparsers)`` that adds a subparser and sets
``func(args) -> int`` as its default. The scenario sections a tool owns (tables of the same TOML
that jaxftc does not read, like ``[montecarlo]``) are the attribute ``sections`` of that
function, a tuple of names: ``simulate`` and ``reproduce`` accept and ignore them, so one file
serves every command. jaxftc never imports those packages directly
(:func:`~jaxftc.commandline.tool_commands`, :func:`~jaxftc.commandline.tool_sections`).

Errors in the input (:class:`~jaxftc.scenario.ScenarioError`) become one line on stderr and
exit code 2, before anything is compiled.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib import metadata
from pathlib import Path

from .commandline import (
    ArgumentParser,
    add_scenario_options,
    enable_dtype,
    load_scenario_args,
    run,
    tool_commands,
    tool_sections,
)


def _cmd_scenario(args) -> int:
    from . import plants
    from .scenario import ScenarioError, default

    if args.plant not in plants.names():
        raise ScenarioError(
            f"--plant {args.plant!r}: unknown plant (valid: {', '.join(plants.names())})"
        )
    sys.stdout.write(default(args.plant).to_toml())
    return 0


def _cmd_simulate(args) -> int:
    scenario, _ = load_scenario_args(args, tool_sections())
    out = Path(args.out)
    enable_dtype(scenario.simulation.dtype)

    import jax
    import numpy as np

    from . import plots
    from .provenance import record, write_json
    from .rollout import build, rollout

    loop = build(scenario)
    key = jax.random.key(scenario.simulation.seed)
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(loop, key).compile()  # compile time reported apart
    t1 = time.perf_counter()
    traj, metrics = jax.block_until_ready(compiled(loop, key))
    t2 = time.perf_counter()
    traj = jax.tree.map(np.asarray, traj)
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
        compile_s=t1 - t0,
        run_s=t2 - t1,
    )
    write_json(out / "summary.json", summary)
    plots.trajectory(traj, scenario, out / "trajectory.png")
    m = summary["metrics"]
    if m["nonfinite"] or m["diverged"]:
        why = "went non-finite" if m["nonfinite"] else "passed the divergence limits"
        hint = (
            " (LuGre is stiff: raise simulation.substeps)"
            if scenario.friction.model == "lugre"
            else ""
        )
        print(f"jaxftc: warning: the run {why} and was frozen there{hint}", file=sys.stderr)
    if args.json:
        print(json.dumps(json.loads((out / "summary.json").read_text()), indent=2))
    else:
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


def build_parser() -> argparse.ArgumentParser:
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
        default="cart_pole",
        metavar="NAME",
        help="plant: cart_pole, two_mass, linear_axis (or one registered from Python)",
    )
    p.set_defaults(func=_cmd_scenario)

    for add in tool_commands():
        add(sub)
    return parser


def _version() -> str:
    try:
        return metadata.version("jaxftc")
    except metadata.PackageNotFoundError:
        return "unknown"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
