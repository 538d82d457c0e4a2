"""``jaxftc compare`` end to end at small size: the leaderboard's numbers recomputed from the
Monte Carlo's runs.csv, resuming without recomputing, and one-line refusals (exit 2)."""

import json
import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxftc import plants
from jaxftc.plants import Parameter, Plant, State


class CrankParams(NamedTuple):
    inertia: jax.Array


@dataclass(frozen=True)
class Crank(Plant):
    """J d(rate)/dt = cos(angle) (u - F): the input's (and friction's) lever changes sign past
    90 degrees, so M1 = cos(angle)/J does on the design-check states (angles up to 2.5 rad)."""

    name: ClassVar = "test_crank"
    title: ClassVar = "crank with a sign-changing lever"
    states: ClassVar = (State("angle", "rad"), State("rate", "rad/s"))
    parameters: ClassVar = (Parameter("inertia", 1.0, "kg m^2", "J"),)
    Params: ClassVar = CrankParams
    velocity_index: ClassVar = 1
    input_unit: ClassVar = "N m"
    output_name, output_unit = "angle", "rad"
    excursion_name, excursion_unit = "angle", "rad"
    divergence_limits: ClassVar = (math.inf, math.inf)

    def drift(self, x, p):
        return (x[1], jnp.zeros_like(x[1]))

    def input_field(self, x, p):
        return (jnp.zeros_like(x[0]), jnp.cos(x[0]) / p.inertia)

    def disturbance_field(self, x, p):
        return (jnp.ones_like(x[0]), jnp.zeros_like(x[0]))

    def decoupled_output(self, x, p):
        return x[1]

    def tracked_output(self, x):
        return x[0]

    def reference_state(self, r, r_dot):
        return (r, r_dot)

    def state_scale(self):
        return (2.5, 1.0)


def _main(argv):
    from tuning.compare.cli import main

    return main(argv)


def _compare_process(argv) -> None:
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "tuning.compare", *argv], capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stderr
    return proc


def _processes() -> int:
    import os

    return min(2, len(os.sched_getaffinity(0)))


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A small comparison as a user runs it: its own process, its jobs shared by one pinned
    process per core (two here). A copy is kept as it was for the layout test, since the
    resume test rewrites the outputs."""
    import shutil

    root = tmp_path_factory.mktemp("compare")
    argv = ["--plant", "two_mass", "--estimators", "nlga,eso", "--tune-steps", "2"]
    argv += ["--batch", "2", "--runs", "6", "--no-progress"]
    argv += ["--set", "montecarlo.duration=2.0", "--set", "plant.kind=two_mass"]
    out = root / "out"
    proc = _compare_process([*argv, "--out", str(out), "--local-processes", str(_processes())])
    (root / "stderr.txt").write_text(proc.stderr)
    shutil.copytree(out, root / "as_run")
    return out, argv, root / "as_run"


def test_compare_writes_the_leaderboard(small):
    out, *_ = small
    for name in ("leaderboard.md", "leaderboard.json", "leaderboard.csv", "run.json"):
        assert (out / name).is_file()
    for name in ("ecdf_tracking_rmse.png", "tuned_gains.png", "two_mass/estimates.png"):
        assert (out / name).stat().st_size > 10_000
    board = json.loads((out / "leaderboard.json").read_text())
    rows = board["plants"]["two_mass"]
    have = {(e["estimator"], e["gains"]) for e in rows}
    assert have == {
        ("none", "-"),
        ("oracle", "-"),
        *((k, v) for k in ("nlga", "eso") for v in ("default", "tuned")),
    }
    means = [e["tracking_rmse"]["mean"] for e in rows]
    assert means == sorted(means)
    for e in rows:
        lo, hi = e["failure_rate_ci"]
        assert 0.0 <= lo <= e["failure_rate"] <= hi <= 1.0


def test_the_summary_line_names_the_best_buildable_estimator(small):
    out, _, _ = small
    board = json.loads((out / "leaderboard.json").read_text())
    rows = board["plants"]["two_mass"]
    best = next(r for r in rows if r["estimator"] not in ("none", "oracle"))
    line = next(x for x in (out.parent / "stderr.txt").read_text().splitlines() if "best" in x)
    assert f"buildable estimators {best['estimator']} ({best['gains']} gains)" in line
    assert "oracle" not in line


def test_leaderboard_numbers_are_the_monte_carlo_runs(small):
    """Means, p95 and the paired difference against nlga (with its bootstrap interval
    containing it) recomputed here from the Monte Carlo's runs.csv."""
    from montecarlo.report import read_csv

    out, *_ = small
    board = json.loads((out / "leaderboard.json").read_text())
    for variant in ("default", "tuned"):
        runs = read_csv(out / "two_mass" / variant / "runs.csv")
        for e in board["plants"]["two_mass"]:
            if e["gains"] not in (variant, "-") or (e["gains"] == "-" and variant == "tuned"):
                continue
            k = e["estimator"]
            x = runs[f"{k}.tracking_rmse"]
            assert e["tracking_rmse"]["mean"] == pytest.approx(x.mean(), rel=1e-12)
            assert e["tracking_rmse"]["p95"] == pytest.approx(np.quantile(x, 0.95), rel=1e-12)
            v = e["control_variation"]["mean"]
            assert v == pytest.approx(runs[f"{k}.control_variation"].mean(), rel=1e-12)
            if k != "nlga":
                d = x - runs["nlga.tracking_rmse"]
                vs = e["vs_nlga"]["tracking_rmse"]
                assert vs["mean"] == pytest.approx(d.mean(), rel=1e-12)
                assert vs["ci"][0] <= vs["mean"] <= vs["ci"][1]
    tuned = json.loads((out / "two_mass" / "tune" / "eso" / "tuned.json").read_text())
    row = next(
        e for e in board["plants"]["two_mass"] if e["estimator"] == "eso" and e["gains"] == "tuned"
    )
    assert row["gain_values"] == tuned["tuned"]
    assert tuned["objective"]["weights"]["compensator_estimate"] == 1.0


def test_compare_resumes_without_recomputing(small):
    """A rerun of the same command finds every job done (the tuned.json and Monte Carlo
    outputs are not rewritten) and rebuilds the same leaderboard; a half-done Monte Carlo
    (summary removed) is completed from its chunks. The rerun is in this process, and gives
    the cores back when it returns."""
    import os

    out, argv, _ = small
    board = json.loads((out / "leaderboard.json").read_text())
    tuned = out / "two_mass" / "tune" / "nlga" / "tuned.json"
    stamp = tuned.stat().st_mtime_ns
    (out / "two_mass" / "tuned" / "summary.json").unlink()
    cores = os.sched_getaffinity(0)
    assert _main([*argv, "--out", str(out)]) == 0
    assert os.sched_getaffinity(0) == cores
    assert tuned.stat().st_mtime_ns == stamp
    again = json.loads((out / "leaderboard.json").read_text())
    assert again["plants"] == board["plants"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--estimators", "nlga,luenberger"], "compare.estimators: 'luenberger' is not one of"),
        (["--plant", "cartpole"], "compare.plants: 'cartpole' is not one of"),
        (["--runs", "0"], "compare.runs = 0"),
        (["--tune-steps", "-1"], "compare.tune_steps = -1"),
        (["--objective", "speed"], "unknown term 'speed'"),
        (["--set", "montecarlo.runs=5"], "montecarlo.runs: set by jaxftc compare"),
        (["--set", "compare.colour=1"], "unknown key compare.colour"),
        (["--set", "montecarlo.duration=2"], "[montecarlo] applies to the scenario's plant"),
        (["--set", "eso.observer_bandwidth=0"], "eso.observer_bandwidth = 0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    code = _main([*argv, "--plant", "two_mass", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists()


def test_an_estimator_the_plant_cannot_host_is_refused(tmp_path, capsys):
    """A registered plant whose M1 changes sign: eso is refused in one line naming it and the
    plant, before anything is compiled."""
    plants.register(Crank())
    code = _main(["--plant", "test_crank", "--estimators", "nlga,eso", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "'eso' divides by M1, which changes sign on plant 'test_crank'" in err[0]


def test_reads_a_jaxftc_scenario_file(tmp_path):
    """The file `jaxftc scenario` prints (every tool's table) is accepted: its plant is the one
    compared, its [montecarlo] distribution used, the Monte Carlo settings compare owns
    ignored, and [compare] read."""
    import argparse

    from jaxftc.cli import main as jaxftc_main
    from tuning.compare.cli import add_arguments, resolve

    path = tmp_path / "s.toml"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert jaxftc_main(["scenario", "--plant", "linear_axis"]) == 0
    text = buf.getvalue().replace("tune_steps = 30", "tune_steps = 7")
    path.write_text(text)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg, scenarios, mc_tables, *_ = resolve(parser.parse_args(["--config", str(path)]))
    assert cfg.plants == ("linear_axis",) and cfg.tune_steps == 7
    assert "runs" not in mc_tables["linear_axis"] and "friction_scale" in mc_tables["linear_axis"]
    assert scenarios["linear_axis"].simulation.dtype == "float64"  # the file sets it


@pytest.mark.slow
def test_the_layout_of_processes_changes_no_result(small, tmp_path):
    """The fixture's comparison (its jobs shared by two pinned processes, the default on two
    cores) run again in one process: the same tuned gains, held-out runs (runs.csv as text) and
    leaderboard, bit for bit; run.json says which layout ran and which process computed what."""
    _, argv, shared = small
    n = _processes()
    alone = tmp_path / "p1"
    _compare_process([*argv, "--out", str(alone), "--local-processes", "1"])
    a = json.loads((shared / "leaderboard.json").read_text())
    b = json.loads((alone / "leaderboard.json").read_text())
    assert a["plants"] == b["plants"]
    for variant in ("default", "tuned"):
        text = (shared / "two_mass" / variant / "runs.csv").read_text()
        assert text == (alone / "two_mass" / variant / "runs.csv").read_text()
    for kind in ("nlga", "eso"):
        x = json.loads((shared / "two_mass" / "tune" / kind / "tuned.json").read_text())
        y = json.loads((alone / "two_mass" / "tune" / kind / "tuned.json").read_text())
        assert x["tuned"] == y["tuned"] and x["evaluation"] == y["evaluation"]
    run = json.loads((shared / "run.json").read_text())
    assert run["processes"] == n and run["layout"].startswith(f"{n} process")
    assert sum(run["jobs_computed_by_process"].values()) == 4
    assert json.loads((alone / "run.json").read_text())["jobs_computed_by_process"] == {"0": 4}
    assert not list((shared / "claims").glob("*.claim"))
