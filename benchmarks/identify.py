"""Identification: speed of the command, and the measurements docs/identify.md reports.

Run::

    python -m benchmarks.identify            # everything (about 10 min on 2 cores)
    python -m benchmarks.identify --only speed

Parts (each writes its rows into ``benchmarks/results/identify.json``, with the machine and the
versions):

- ``speed``: ``jaxftc identify`` on a 25,000-sample linear-axis record (the EMPS length), four
  parameters, the whole command in a fresh process (compile included), median of ``--repeats``;
  the time per Levenberg-Marquardt step from ``identified.json``.
- ``smoothing``: the bias of the ``tanh`` smoothing: one EMPS-like closed-loop record (speeds up
  to 0.2 m/s, exact sign friction, the shipped noise) fitted with eps = 1e-2, 1e-3, 1e-4 m/s.
- ``recovery``: 20 records with parameters drawn away from the defaults: the errors against
  the truth in reported standard errors (bootstrap, sandwich, white), the largest relative
  errors.
- ``idim``: IDIM-LS and output error on the same record with position noise 1e-5 m.
- ``lugre``: LuGre's parameters, static and dynamic, from a record with reversals.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
AXIS = ("plant.mass", "friction.coulomb", "friction.viscous", "friction.offset")
TRUTH = {
    "plant.mass": 100.0,
    "friction.coulomb": 22.0,
    "friction.viscous": 190.0,
    "friction.offset": -2.5,
}


def _setup():
    import jax

    jax.config.update("jax_enable_x64", True)


def _base(tmp: Path, duration: float, **overrides):
    import numpy as np

    import jaxftc
    from jaxftc import records

    dt = 1e-3
    t = np.arange(int(round(duration / dt))) * dt
    r = 0.1 * np.sin(2 * np.pi * t / 5.0) + 0.01 * np.sin(2 * np.pi * t / 0.7)
    path = tmp / f"reference_{duration:g}.npz"
    records.save(records.from_arrays(t, r, None, r), path)
    return jaxftc.default_scenario("linear_axis").with_overrides(
        {
            "simulation.duration": duration,
            "compensator.kind": "none",
            "compensator.switch_on": 0.0,
            "initial.state": [0.0, 0.0],
            "reference.kind": "recorded",
            "record.file": str(path),
            **overrides,
        }
    )


def _record(scenario, seed, position_noise=None):
    import jax
    import numpy as np

    import jaxftc
    from jaxftc import records

    if position_noise is not None:
        std = list(scenario.noise.state_std)
        std[0] = position_noise
        scenario = scenario.with_overrides({"noise.state_std": std})
    traj, _ = jaxftc.simulate(scenario, key=jax.random.key(seed))
    return records.from_arrays(
        traj.time, np.asarray(traj.measured_state[:, 0]), traj.control, traj.reference
    )


def speed(tmp: Path, repeats: int) -> dict:
    from jaxftc import records

    base = _base(tmp, 25.0)
    path = tmp / "emps_like.csv"
    records.save(_record(base.with_overrides(TRUTH), 1), path)
    walls, step = [], None
    for i in range(repeats):
        out = tmp / f"speed{i}"
        cmd = [sys.executable, "-m", "identification", str(path), "--out", str(out), "--quiet"]
        cmd += ["--params", ",".join(AXIS)]
        tic = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT)
        walls.append(time.perf_counter() - tic)
        fit = json.loads((out / "identified.json").read_text())["identified"]["fit"]
        step = fit["step_time_s"]
        iterations = fit["iterations"]
    return {
        "samples": 25000,
        "parameters": len(AXIS),
        "starts": 4,
        "bootstrap": 32,
        "command_wall_s": walls,
        "command_wall_median_s": statistics.median(walls),
        "step_s": step,
        "iterations": iterations,
    }


def _fit(record, base, names, **options):
    import identification

    r = identification.identify(record, base, list(names), **options)
    return {
        n: {"value": float(v), "std_error": float(e)}
        for n, v, e in zip(r.names, r.values, r.std_errors, strict=True)
    }, r


def _relative(found: dict, truth: dict) -> dict:
    return {n: 100 * (found[n]["value"] / truth[n] - 1) for n in truth}


def smoothing(tmp: Path) -> list[dict]:
    base = _base(tmp, 25.0)
    record = _record(base.with_overrides(TRUTH), 2)
    rows = []
    for eps in (1e-2, 1e-3, 1e-4):
        found, _ = _fit(record, base, AXIS, smoothing=eps, starts=2)
        rows.append({"smoothing": eps, "fit": found, "error_percent": _relative(found, TRUTH)})
    return rows


def recovery(tmp: Path, seeds: int) -> dict:
    import numpy as np

    import identification
    from identification import output_error
    from tuning.parameters import resolve

    base = _base(tmp, 25.0)
    rng = np.random.default_rng(1)
    truths, outputs = [], []
    for seed in range(seeds):
        t = {
            "plant.mass": 95.1089 * rng.uniform(0.85, 1.15),
            "friction.coulomb": 20.3935 * rng.uniform(0.7, 1.3),
            "friction.viscous": 203.5034 * rng.uniform(0.7, 1.3),
            "friction.offset": rng.uniform(-5.0, 0.0),
        }
        record = _record(base.with_overrides(t), 100 + seed)
        truths.append([t[n] for n in AXIS])
        outputs.append(record.output)
    truths = np.array(truths)
    fit_s = identification.fit_scenario(base, record, identification.default_smoothing(base))
    params = resolve(fit_s, list(AXIS), identify=True, field="identify.params")
    fits = output_error.fit_many(
        identification.fit_loop(fit_s, record),
        params,
        np.stack(outputs),
        starts=1,
        max_steps=40,
        noise=(base.noise.state_std, base.disturbance.std),
    )
    values = np.stack([f.values for f in fits])
    out = {"records": seeds, "duration_s": 25.0}
    for kind in ("std_errors", "std_errors_sandwich", "std_errors_white"):
        z = (values - truths) / np.stack([getattr(f, kind) for f in fits])
        out[kind] = {
            "all_within_3_se": float(np.mean(np.all(np.abs(z) < 3, axis=1))),
            "within_3_se": dict(zip(AXIS, np.mean(np.abs(z) < 3, axis=0).tolist(), strict=True)),
            "z_std": dict(zip(AXIS, z.std(axis=0).tolist(), strict=True)),
        }
    rel = 100 * np.abs(values / truths - 1)
    out["max_relative_error_percent"] = dict(zip(AXIS, rel.max(axis=0).tolist(), strict=True))
    out["median_relative_error_percent"] = dict(
        zip(AXIS, np.median(rel, axis=0).tolist(), strict=True)
    )
    return out


def idim(tmp: Path) -> dict:
    from identification import idim as _idim

    base = _base(tmp, 25.0)
    record = _record(base.with_overrides(TRUTH), 3, position_noise=1e-5)
    found, _ = _fit(record, base, AXIS, starts=2)
    ls = _idim.idim(record)
    least = {
        n: {"value": float(v), "std_error": float(e)}
        for n, v, e in zip(ls.names, ls.values, ls.std_errors, strict=True)
    }
    return {
        "position_noise_m": 1e-5,
        "output_error": found,
        "output_error_percent": _relative(found, TRUTH),
        "idim": least,
        "idim_percent": _relative(least, TRUTH),
    }


def lugre(tmp: Path) -> dict:
    model = {
        "friction.model": "lugre",
        "friction.coulomb": 20.0,
        "friction.static": 30.0,
        "friction.stribeck_velocity": 0.01,
        "friction.viscous": 200.0,
    }
    base = _base(tmp, 25.0, **model)
    truth = {
        "friction.coulomb": 23.0,
        "friction.static": 34.0,
        "friction.stribeck_velocity": 0.012,
        "friction.viscous": 185.0,
        "friction.lugre_stiffness": 1.2e4,
        "friction.lugre_damping": 80.0,
    }
    record = _record(base.with_overrides(truth), 4)
    found, _ = _fit(record, base, truth, starts=2)
    return {
        "truth": truth,
        "fit": found,
        "relative_std_error_percent": {
            n: 100 * found[n]["std_error"] / abs(found[n]["value"]) for n in truth
        },
        "error_in_std_errors": {
            n: (found[n]["value"] - truth[n]) / found[n]["std_error"] for n in truth
        },
    }


PARTS = ("speed", "smoothing", "recovery", "idim", "lugre")
MARKDOWN = ROOT / "docs" / "identify" / "measured.md"
"""The docs' tables, written from the results (``--markdown``, the default)."""

_SHORT = {
    "plant.mass": "M",
    "friction.coulomb": "Fc",
    "friction.viscous": "Fv",
    "friction.offset": "offset",
    "friction.static": "Fs",
    "friction.stribeck_velocity": "vs",
    "friction.lugre_stiffness": "sigma0",
    "friction.lugre_damping": "sigma1",
}


def markdown(results: dict) -> str:
    """The measured tables of docs/identify.md."""
    m = results["provenance"]["machine"]
    lines = [
        f"Measured by `python -m benchmarks.identify` on {m.get('cpu', '?')} "
        f"({m.get('logical_cores', '?')} logical cores), float64; the records are the linear "
        "axis's loop with an EMPS-like reference (a 0.1 m, 5 s stroke with a 0.01 m, 0.7 s "
        "ripple: speeds up to 0.2 m/s, reversals at several speeds), 1 kHz, the shipped "
        "noise (1e-6 m, 1e-3 m/s), exact-sign friction.",
        "",
    ]
    if "speed" in results:
        r = results["speed"]
        lines += [
            f"**Speed.** `jaxftc identify` on a {r['samples']:,}-sample record (the EMPS "
            f"length), {r['parameters']} parameters, {r['starts']} starts, {r['bootstrap']} "
            f"bootstrap replicates, the whole command in a fresh process, compile included: "
            f"median {r['command_wall_median_s']:.1f} s of {len(r['command_wall_s'])} runs "
            f"({', '.join(f'{w:.1f}' for w in r['command_wall_s'])} s); "
            f"{r['step_s']:.2f} s per Levenberg-Marquardt step (all starts together), "
            f"{r['iterations']} steps.",
            "",
        ]
    if "smoothing" in results:
        lines += [
            "**The smoothing's bias** (one 25 s record; error against the truth, and the "
            "reported standard error, in % of the truth):",
            "",
            "| eps (m/s) | M | Fc | Fv | offset |",
            "| --- | --- | --- | --- | --- |",
        ]
        for row in results["smoothing"]:
            cells = []
            for n in AXIS:
                err = row["error_percent"][n]
                se = 100 * row["fit"][n]["std_error"] / abs(TRUTH[n])
                cells.append(f"{err:+.2f} (± {se:.2f})")
            lines.append(f"| {row['smoothing']:g} | " + " | ".join(cells) + " |")
        lines.append("")
    if "recovery" in results:
        r = results["recovery"]
        lines += [
            f"**Recovery and calibration** ({r['records']} records of {r['duration_s']:g} s, "
            "parameters drawn away from the defaults: M x U(0.85, 1.15), Fc and Fv x "
            "U(0.7, 1.3), offset U(-5, 0) N). The share of records with every parameter "
            "within 3 standard errors of the truth, and per parameter the spread of "
            "(estimate - truth) / standard error (1 when calibrated):",
            "",
            "| standard error | all within 3 SE | spread M | Fc | Fv | offset |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for kind, label in (
            ("std_errors", "bootstrap (reported)"),
            ("std_errors_sandwich", "Newey-West sandwich"),
            ("std_errors_white", "white s² (JᵀJ)⁻¹"),
        ):
            z = r[kind]["z_std"]
            lines.append(
                f"| {label} | {100 * r[kind]['all_within_3_se']:.0f} % | "
                + " | ".join(f"{z[n]:.2f}" for n in AXIS)
                + " |"
            )
        e = r["max_relative_error_percent"]
        med = r.get("median_relative_error_percent", {})
        lines += [
            "",
            "Relative errors over the records, median / largest: "
            + ", ".join(
                f"{_SHORT[n]} {med.get(n, float('nan')):.2f} / {e[n]:.2f} %" for n in AXIS[:3]
            )
            + " (the offset's are relative to values near 0).",
            "",
        ]
    if "idim" in results:
        r = results["idim"]
        lines += [
            f"**IDIM-LS against output error** on one record with position noise "
            f"{r['position_noise_m']:g} m (error against the truth, %):",
            "",
            "| method | M | Fc | Fv | offset |",
            "| --- | --- | --- | --- | --- |",
        ]
        for key, label in (("idim_percent", "idim"), ("output_error_percent", "output_error")):
            lines.append(f"| {label} | " + " | ".join(f"{r[key][n]:+.2f}" for n in AXIS) + " |")
        lines += [
            "",
            "The derivatives of the noisy position bias IDIM (errors in variables, the mass "
            "most); the output-error fit compares positions and is not biased by it.",
            "",
        ]
    if "lugre" in results:
        r = results["lugre"]
        names = list(r["truth"])
        lines += [
            "**LuGre** (one 25 s record with reversals; every parameter fitted):",
            "",
            "| | " + " | ".join(_SHORT[n] for n in names) + " |",
            "| --- | " + " | ".join("---" for _ in names) + " |",
            "| truth | " + " | ".join(f"{r['truth'][n]:.4g}" for n in names) + " |",
            "| identified | " + " | ".join(f"{r['fit'][n]['value']:.4g}" for n in names) + " |",
            "| standard error, % | "
            + " | ".join(f"{r['relative_std_error_percent'][n]:.2g}" for n in names)
            + " |",
            "",
        ]
        loose = [_SHORT[n] for n in names if r["relative_std_error_percent"][n] > 20]
        tight = [_SHORT[n] for n in names if r["relative_std_error_percent"][n] <= 20]
        lines += [
            f"This record determines {', '.join(tight)} (standard errors of a few % or less); "
            f"it cannot determine {', '.join(loose) or 'none'} (standard errors over 20 %: "
            "the breakaway bump lives in a narrow band of speeds the record crosses quickly "
            "at each reversal). Every estimate is within "
            f"{max(abs(v) for v in r['error_in_std_errors'].values()):.1f} standard errors of "
            "the truth.",
            "",
        ]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.identify", description=__doc__)
    p.add_argument("--only", default=",".join(PARTS), help="comma-separated parts")
    p.add_argument("--repeats", type=int, default=3, help="runs of the speed command")
    p.add_argument("--seeds", type=int, default=20, help="records of the recovery study")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "identify.json"))
    p.add_argument(
        "--no-markdown", dest="markdown", action="store_false", help="leave docs/ unchanged"
    )
    args = p.parse_args(argv)
    _setup()
    from jaxftc.cli import provenance

    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for part in [p for p in args.only.split(",") if p and p != "none"]:
            tic = time.perf_counter()
            if part == "speed":
                results[part] = speed(tmp, args.repeats)
            elif part == "recovery":
                results[part] = recovery(tmp, args.seeds)
            else:
                results[part] = globals()[part](tmp)
            print(f"{part}: {time.perf_counter() - tic:.0f} s", file=sys.stderr)
            print(json.dumps(results[part], indent=1))
            results["provenance"] = provenance.record()
            provenance.write_json(out, results)
    if args.markdown:
        MARKDOWN.parent.mkdir(parents=True, exist_ok=True)
        MARKDOWN.write_text(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
