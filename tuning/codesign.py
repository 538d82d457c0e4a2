"""Co-design: the paper's gains against filter-only tuning against joint controller + filter
tuning, on held-out runs, for each plant with an LQR controller.

    python -m tuning.codesign [--plants cart_pole,two_mass] [--steps 100] [--out docs/tune/codesign]

For each plant, two ``jaxftc tune`` runs with the same objective, training distribution, batch,
seeds and step budget: filter only (``filter.forgetting_factor``, ``filter.bandwidth``) and joint
(``controller.state_weight``, ``controller.input_weight`` and the two filter gains: the LQR gain
follows ``Q``, ``R`` inside JAX). The objective is the tracking mean square plus the control
effort weighted as ``jaxftc tune`` does by default when a controller weight is tuned
(:func:`tuning.run.effort_weight`: the effort term is :data:`~tuning.run.EFFORT_SHARE` of the
tracking term at the paper's gains, on the training batch), given explicitly to both runs so
that they optimise the same objective: the tuner then pays for a stiffer controller and cannot
win by raising the gains until ``u`` saturates. Writes each run's outputs under
``OUT/<plant>/{filter,joint}/`` and the table ``OUT/codesign.md`` and ``.json`` (held-out batch,
exact friction).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

import jaxftc
from jaxftc.cli.provenance import atomic_write_bytes, record, write_json

from .config import TuningConfig
from .run import EFFORT_SHARE, default_smoothing, effort_weight, tune
from .setting import monte_carlo_setting

FILTER = ["filter.forgetting_factor", "filter.bandwidth"]
CONTROLLER = ["controller.state_weight", "controller.input_weight"]
LQR_PLANTS = ("cart_pole", "two_mass")


def run(plants, steps: int, out: Path, log=None) -> dict:
    """Both tunings per plant; returns (and writes) the table."""
    rows = []
    for name in plants:
        scenario, dist = monte_carlo_setting(jaxftc.default_scenario(name), {})
        base = TuningConfig.from_table({"steps": steps, "objective": {"tracking": 1.0}})
        smoothing = default_smoothing(scenario) if base.smoothing is None else base.smoothing
        weight = effort_weight(scenario, dist, base, smoothing)
        objective = {"tracking": 1.0, "control_effort": weight}
        results = {}
        for label, names in (("filter", FILTER), ("joint", CONTROLLER + FILTER)):
            config = TuningConfig.from_table(
                {"steps": steps, "params": names, "objective": objective}
            )
            results[label] = tune(
                scenario, config, dist, out=out / name / label, log=log, record=record(scenario)
            )
        held = {k: r["evaluation"]["heldout_exact"] for k, r in results.items()}
        for label, entry in (
            ("paper gains", held["filter"]["initial"]),
            ("filter tuned", held["filter"]["tuned"]),
            ("filter + controller tuned", held["joint"]["tuned"]),
        ):
            rows.append({"plant": name, "design": label, "effort_weight": weight, **entry})
        rows[-1]["tuned"] = results["joint"]["tuned"]
        rows[-2]["tuned"] = results["filter"]["tuned"]
    write_json(out / "codesign.json", {**record(), "effort_share": EFFORT_SHARE, "rows": rows})
    atomic_write_bytes(out / "codesign.md", markdown(rows).encode())
    return {"rows": rows}


def markdown(rows) -> str:
    lines = [
        f"Held-out batch (64 runs, exact friction); objective tracking MS + w x effort MS, w set "
        f"so that the effort term is {EFFORT_SHARE:g} of the tracking term at the paper's gains.",
        "",
        "| plant | design | objective | tracking RMS | friction-estimate RMS | control effort |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        plant = jaxftc.plants.get(r["plant"])
        lines.append(
            f"| {r['plant']} | {r['design']} | {r['objective']:.4g} | {r['tracking_rms']:.4g} "
            f"{plant.output_unit} | {r['friction_estimate_rms']:.4g} {plant.input_unit} | "
            f"{r['control_effort_rms']:.4g} {plant.input_unit} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tuning.codesign", description=__doc__.splitlines()[0]
    )
    p.add_argument("--plants", default=",".join(LQR_PLANTS))
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--out", type=Path, default=Path("docs/tune/codesign"))
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    plants = [s.strip() for s in args.plants.split(",") if s.strip()]
    result = run(plants, args.steps, args.out, log=lambda m: print(m, file=sys.stderr))
    print(markdown(result["rows"]), end="")
    print(json.dumps({"out": str(args.out)}), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
