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

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow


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
    # The jobs' claims (two processes shared them) are gone, and so is their folder.
    assert not (out / "claims").exists()


def test_the_summary_line_names_the_best_buildable_estimator(small):
    out, _, _ = small
    board = json.loads((out / "leaderboard.json").read_text())
    rows = board["plants"]["two_mass"]
    best = next(r for r in rows if r["estimator"] not in ("none", "oracle"))
    line = next(x for x in (out.parent / "stderr.txt").read_text().splitlines() if "best" in x)
    assert f"buildable estimators {best['estimator']} ({best['gains']} gains)" in line
    assert "oracle" not in line


def _tunings(out) -> dict[str, dict]:
    """Each estimator's tuned.json (what jaxftc tune wrote: the source of the marks)."""
    tune = out / "two_mass" / "tune"
    return {k: json.loads((tune / k / "tuned.json").read_text()) for k in ("nlga", "eso")}


def test_tunings_stopped_short_are_marked_in_the_lines_and_the_leaderboard(small):
    """Two optimiser steps do not converge (tuned.json: converged false, 'reached steps = 2'):
    each tuning's line says so and reads its held-out objective at the defaults and tuned
    (tuned.json's numbers); the summary line counts them; leaderboard.json, .csv and .md mark
    each tuned row (and only those) from its tuning's outcome."""
    import csv

    out, _, _ = small
    tunings = _tunings(out)
    stopped = {k for k, t in tunings.items() if not t["optimisation"]["converged"]}
    assert stopped == {"nlga", "eso"}, {k: t["optimisation"]["reason"] for k, t in tunings.items()}
    lines = (out.parent / "stderr.txt").read_text().splitlines()
    for kind, t in tunings.items():
        h = t["evaluation"]["heldout_exact"]
        line = next(x for x in lines if x.startswith(f"two_mass: {kind} tuned "))
        assert (
            f"its objective on 2 held-out runs {h['initial']['objective']:.4g} at the default "
            f"gains -> {h['tuned']['objective']:.4g} tuned; not converged (stopped at the "
            "2-step budget)"
        ) in line, line
        assert "training objective" not in line
    best = next(x for x in lines if "best tracking" in x)
    assert "2 of 2 tunings not converged (" in best, best
    assert best.endswith(": stopped at the 2-step budget, see --tune-steps)"), best

    board = json.loads((out / "leaderboard.json").read_text())
    rows = board["plants"]["two_mass"]
    with open(out / "leaderboard.csv", newline="") as f:
        table = {(r["estimator"], r["gains"]): r for r in csv.DictReader(f)}
    md = (out / "leaderboard.md").read_text()
    for e in rows:
        key = (e["estimator"], e["gains"])
        if e["gains"] != "tuned":
            assert "tuning" not in e and table[key]["tuning_converged"] == ""
            continue
        o = tunings[e["estimator"]]["optimisation"]
        assert e["tuning"] == {
            "converged": o["converged"],
            "reason": o["reason"],
            "steps_taken": o["steps_taken"],
            "steps": 2,
        }
        row = table[key]
        assert (row["tuning_converged"], row["tuning_steps_taken"]) == ("False", "2")
        assert row["tuning_stopped_because"] == "reached steps = 2"
        assert f"| {e['estimator']} | tuned (not converged) | " in md
    summary = md.split("## Summary", 1)[1].split("## two_mass", 1)[0]
    for kind in ("nlga", "eso"):
        cells = next(x for x in summary.splitlines() if x.startswith(f"| {kind} |"))
        assert cells.split("|")[2].strip().endswith("(not converged)"), cells
    assert "the tuning stopped at the 2-step budget without converging" in summary
    assert md.count("| tuned (not converged) |") == 2 and "| tuned |" not in md


def _board_and_config(out):
    from tuning.compare import from_table

    board = json.loads((out / "leaderboard.json").read_text())
    s = board["settings"]
    return board, from_table(s, s["plants"])


def test_the_gains_figure_hatches_the_tunings_that_did_not_converge(small):
    """The bars drawn are the leaderboard's tuned / default gain ratios; those of a tuning
    that did not converge are hatched, with a legend saying so; a converged one is not."""
    import matplotlib.pyplot as plt

    from tuning.compare import leaderboard

    out, _, _ = small
    board, cfg = _board_and_config(out)
    rows = board["plants"]["two_mass"]

    def bars(board):
        fig = leaderboard.gains_figure(cfg, board)
        ax = fig.axes[0]
        names = [t.get_text() for t in ax.get_yticklabels()]
        drawn = {n: (p.get_width(), p.get_hatch()) for n, p in zip(names, ax.patches, strict=True)}
        legend = [t.get_text() for g in fig.legends for t in g.get_texts()]
        plt.close(fig)
        return drawn, legend

    drawn, legend = bars(board)
    expected = {}
    for e in rows:
        if e["gains"] == "tuned":
            default = next(
                r["gain_values"]
                for r in rows
                if r["estimator"] == e["estimator"] and r["gains"] == "default"
            )
            for k, v in e["gain_values"].items():
                expected[k] = (math.log10(v / default[k]), "//")
    assert (
        drawn.keys()
        == expected.keys()
        == {
            "filter.forgetting_factor",
            "filter.bandwidth",
            "eso.observer_bandwidth",
        }
    )
    for k, (width, hatch) in drawn.items():
        assert width == pytest.approx(expected[k][0], rel=1e-12) and hatch == "//", k
    assert legend == ["hatched: tuning not converged (the gains where the optimiser stopped)"]
    # Had eso's tuning converged: its bar plain, nlga's still hatched.
    for e in rows:
        if e["estimator"] == "eso" and e["gains"] == "tuned":
            e["tuning"] = {**e["tuning"], "converged": True}
    drawn, _ = bars(board)
    assert drawn["eso.observer_bandwidth"][1] is None
    assert drawn["filter.bandwidth"][1] == drawn["filter.forgetting_factor"][1] == "//"
    for e in rows:
        if e["gains"] == "tuned":
            e["tuning"] = {**e["tuning"], "converged": True}
    drawn, legend = bars(board)
    assert {h for _, h in drawn.values()} == {None} and legend == []


def _labelled_ticks(ax) -> list[tuple[float, str]]:
    """The major ticks inside the x axis's view that carry a label, as drawn."""
    ax.figure.canvas.draw()
    lo, hi = sorted(ax.get_xlim())
    locs = ax.xaxis.get_majorticklocs()
    labels = ax.xaxis.get_major_formatter().format_ticks(locs)
    return [(x, t) for x, t in zip(locs, labels, strict=True) if lo <= x <= hi and t.strip()]


def test_the_ecdf_log_axis_has_readable_ticks(small):
    """The comparison's ECDF (its runs span about one decade here): a log axis with at least
    three labelled ticks, all inside the runs' range of tracking RMSE."""
    import matplotlib.pyplot as plt

    from montecarlo.report import read_csv
    from tuning.compare import leaderboard

    out, _, _ = small
    _, cfg = _board_and_config(out)
    fig = leaderboard.ecdf_figure(cfg, out)
    ax = fig.axes[0]
    values = np.concatenate(
        [
            read_csv(out / "two_mass" / v / "runs.csv")[f"{k}.tracking_rmse"]
            for v in ("default", "tuned")
            for k in cfg.kinds
        ]
    )
    ticks = _labelled_ticks(ax)
    plt.close(fig)
    assert ax.get_xscale() == "log"
    assert len(ticks) >= 3, ticks
    assert values.min() / 2.5 <= min(x for x, _ in ticks) <= max(x for x, _ in ticks)
    assert max(x for x, _ in ticks) <= values.max() * 2.5


@pytest.mark.parametrize(
    "low, high",
    [(1.5e-3, 2.4e-2), (1e-6, 1.0), (1e-5, 1e5), (0.11, 0.45), (1.0, 2.0), (3.5, 3.6)],
)
def test_log_ticks_label_at_least_three_ticks(low, high):
    """Data over many decades, several, about one, under one, down to a few percent: a log
    axis with three labelled ticks or more within the data's range, and not crowded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tuning.compare.leaderboard import log_ticks

    fig, ax = plt.subplots()
    ax.plot([low, high], [0, 1])
    log_ticks(ax, low, high)
    ticks = _labelled_ticks(ax)
    plt.close(fig)
    assert ax.get_xscale() == "log"
    inside = [x for x, _ in ticks if low * (1 - 1e-9) <= x <= high * (1 + 1e-9)]
    assert len(inside) >= 3, ticks
    assert len(ticks) <= 12, ticks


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


def test_compare_resumes_without_recomputing(small, capsys):
    """A rerun of the same command finds every job done (the tuned.json and Monte Carlo
    outputs are not rewritten) and rebuilds the same leaderboard; a half-done Monte Carlo
    (summary removed) is completed from its chunks, and the rerun says that it resumes, from
    where. The rerun is in this process, and gives the cores back when it returns."""
    import os

    out, argv, _ = small
    board = json.loads((out / "leaderboard.json").read_text())
    tuned = out / "two_mass" / "tune" / "nlga" / "tuned.json"
    stamp = tuned.stat().st_mtime_ns
    (out / "two_mass" / "tuned" / "summary.json").unlink()
    cores = os.sched_getaffinity(0)
    capsys.readouterr()
    assert _main([*argv, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert (
        f"compare: resuming {out}: 3 of 4 jobs done; continuing from their saved steps and "
        "chunks: two_mass tuned Monte Carlo\n"
    ) in err, err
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
    assert not (shared / "claims").exists()
