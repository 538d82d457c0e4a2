"""The ``jaxftc`` console script.

Subcommands of jaxftc itself: ``simulate``, ``reproduce``, ``scenario``. Tools built on jaxftc
(``montecarlo``, ``tuning``) add theirs through the ``jaxftc.commands`` entry-point group: each
entry point names a function ``add_parser(subparsers)`` that adds a subparser and sets
``func(args) -> int`` as its default. jaxftc never imports those packages directly.

Errors in the input (:class:`~jaxftc.scenario.ScenarioError`) become one line on stderr and
exit code 2, before anything is compiled.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from importlib import metadata
from pathlib import Path

from .scenario import ScenarioError

EXIT_USAGE = 2
TOOL_SECTIONS = ("montecarlo", "tuning")
"""Sections of a scenario TOML owned by the tools built on jaxftc: ``simulate`` and
``reproduce`` accept and ignore them, so one file serves every command."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other bad input
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def add_scenario_options(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeatable ``--set section.key=value``."""
    parser.add_argument("--config", metavar="FILE", help="scenario TOML (see `jaxftc scenario`)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one scenario value (TOML syntax; repeatable)",
    )


def load_scenario_args(args, extra_sections=()):
    """Validated ``(scenario, extras)`` from ``--config``/``--set`` (see :func:`scenario.load`)."""
    from .scenario import load

    return load(args.config, args.overrides, extra_sections)


def enable_dtype(dtype: str) -> None:
    """Turn on 64-bit JAX when the run asks for float64 (must precede any JAX computation)."""
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)


def provenance(scenario=None, seed=None, **extra) -> dict:
    """The record written next to every output: command, versions, machine, scenario, seed."""
    from .provenance import machine, versions

    out = {
        "command": " ".join(shlex.quote(a) for a in sys.argv),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": versions(),
        "machine": machine(),
    }
    if scenario is not None:
        out["scenario"] = scenario.to_dict()
    if seed is not None:
        out["seed"] = seed
    out.update(extra)
    return out


def _cmd_scenario(args) -> int:
    from .scenario import Scenario

    sys.stdout.write(Scenario().to_toml())
    return 0


def _cmd_simulate(args) -> int:
    scenario, _ = load_scenario_args(args, TOOL_SECTIONS)
    out = Path(args.out)
    enable_dtype(scenario.simulation.dtype)

    import jax
    import numpy as np

    from . import plots
    from .provenance import write_json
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
    summary = provenance(
        scenario,
        seed=scenario.simulation.seed,
        metrics={k: np.asarray(v).item() for k, v in metrics._asdict().items()},
        metrics_window_s=list(scenario.window),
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
        print(
            f"tracking RMSE {m['tracking_rmse']:.4g} m, friction-estimate RMSE "
            f"{m['friction_estimate_rmse']:.4g} N, max |theta| {m['max_abs_angle']:.3g} rad "
            f"over t in [{scenario.window[0]:g}, {scenario.window[1]:g}) s -> {out}",
            file=sys.stderr,
        )
    return 0


def _cmd_reproduce(args) -> int:
    from .reproduce import main as reproduce_main

    return reproduce_main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxftc",
        description="Friction compensation as active fault-tolerant control (NLGA filter + LQR).",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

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
        help="seeds of the robustness sweep of the claims (default 32)",
    )
    p.add_argument("--json", action="store_true", help="print the metrics on stdout")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("scenario", help="print the default scenario as TOML")
    p.set_defaults(func=_cmd_scenario)

    for ep in metadata.entry_points(group="jaxftc.commands"):
        try:
            add = ep.load()
        except (ImportError, AttributeError) as e:
            print(f"jaxftc: warning: command {ep.name!r} unavailable ({e})", file=sys.stderr)
            continue
        add(sub)
    return parser


def _version() -> str:
    try:
        return metadata.version("jaxftc")
    except metadata.PackageNotFoundError:
        return "unknown"


def run(func, args) -> int:
    """Call ``func(args)``, turning input errors into one line on stderr and exit code 2."""
    try:
        return func(args)
    except ScenarioError as e:
        print(f"jaxftc: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("jaxftc: interrupted", file=sys.stderr)
        return 130


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
