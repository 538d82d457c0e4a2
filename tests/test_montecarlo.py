"""Monte Carlo: reproducibility (chunks, resume, devices), failures as data, outputs, refusals,
bad input, float32 against float64, and the statistics against closed forms."""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxftc
from jaxftc.distribution import sample
from jaxftc.plants import cart_pole as plant
from montecarlo import cli, config, report, runner, stats, store
from montecarlo.engine import NOISE_STREAM, Engine, envelope, run_keys
from montecarlo.processes import Processes

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--set", "montecarlo.duration=0.5", "--set", "montecarlo.envelope_runs=3"]


def _cfg(runs=6, chunk=4, dtype="float64", **table):
    table = {"duration": 0.5, "envelope_runs": 3, **table}
    return config.from_tables(jaxftc.Scenario(), table, runs=runs, chunk_size=chunk, dtype=dtype)


@pytest.fixture(scope="module")
def reference_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "ref"
    flags = os.environ.get("XLA_FLAGS")
    assert (
        cli.main(["--runs", "6", "--chunk-size", "2", "--no-progress", "--out", str(out)] + SHORT)
        == 0
    )
    # Called from Python, the command leaves the process's XLA options as they were.
    assert os.environ.get("XLA_FLAGS") == flags
    return out


def test_outputs(reference_dir):
    cols = report.read_csv(reference_dir / "runs.csv")
    np.testing.assert_array_equal(cols["index"], np.arange(6))
    assert set(cols["nlga.status"]) == {"ok"}
    # draws within the default supports
    assert np.all((cols["plant.cart_mass"] >= 0.9) & (cols["plant.cart_mass"] <= 1.1))
    assert np.all(np.abs(cols["initial.pole_angle"]) <= 0.05)
    summary = json.loads((reference_dir / "summary.json").read_text())
    nlga = summary["compensators"]["nlga"]["tracking_rmse"]
    assert nlga["n"] == 6
    np.testing.assert_allclose(nlga["mean"], cols["nlga.tracking_rmse"].mean(), rtol=1e-12)
    np.testing.assert_allclose(nlga["median"], np.median(cols["nlga.tracking_rmse"]), rtol=1e-12)
    model = summary["compensators"]["model"]["friction_estimate_rmse"]
    np.testing.assert_allclose(
        model["mean"], cols["model.model_friction_estimate_rmse"].mean(), rtol=1e-12
    )
    d = summary["paired_differences"]["nlga-model"]["tracking_rmse"]
    diff = cols["nlga.tracking_rmse"] - cols["model.tracking_rmse"]
    np.testing.assert_allclose(d["mean"], diff.mean(), rtol=1e-12)
    assert d["win_rate"] == np.mean(diff < 0)
    run = json.loads((reference_dir / "run.json").read_text())
    assert run["dtype"] == "float64" and run["runs_computed"] == 6 and run["compile_s"] > 0
    for png in ("ecdf_tracking_rmse.png", "ecdf_friction_estimate_rmse.png", "sensitivity.png"):
        assert (reference_dir / png).stat().st_size > 1000
    assert (reference_dir / "friction_error_envelope.png").exists()
    assert (reference_dir / "ageing.png").exists() and summary["ageing"] is not None
    # the stored configuration reads back to the same one
    assert config.same(config.from_toml_file(reference_dir / "config.toml"), _cfg(chunk=2))


def test_common_random_numbers_and_per_run_keys(reference_dir):
    """A run's draws and noise depend on its index only; all compensators share the noise."""
    cols = report.read_csv(reference_dir / "runs.csv")
    cfg = _cfg(chunk=2)
    loop = jaxftc.build(cfg.scenario)
    one = Engine(loop, cfg.distribution, cfg.seed, 1)
    res = one.run_chunk(4, 5)  # run 4 on its own, in a chunk of one
    np.testing.assert_allclose(res.metrics["tracking_rmse"][0, 1], cols["nlga.tracking_rmse"][4])
    np.testing.assert_allclose(res.draws["friction.coulomb"][0], cols["friction.coulomb"][4])
    # every compensator of a run sees the same noise key: rerun each one alone, independently
    k_sample, k_noise = run_keys(jax.random.key(cfg.seed), 4)
    sampled, draws = sample(cfg.distribution, loop.with_config(noise_stream=NOISE_STREAM), k_sample)
    np.testing.assert_allclose(draws["plant.cart_mass"], cols["plant.cart_mass"][4], rtol=1e-15)
    for c in ("none", "nlga", "model", "oracle"):
        m = jax.jit(jaxftc.rollout_metrics)(sampled.with_compensator(c), k_noise)
        np.testing.assert_allclose(m.tracking_rmse, cols[f"{c}.tracking_rmse"][4], rtol=1e-12)


def test_envelope_recorded_in_the_chunks_is_a_separate_recording(reference_dir):
    """The chunk program records the first runs' estimate errors in the same pass as the
    metrics; a program of its own (engine.envelope, rollout every k samples) gives them too."""
    cfg = _cfg(chunk=2)
    kept = {}
    for path in sorted((reference_dir / "chunks").glob("c*.npz")):
        with np.load(path) as z:
            for name in z.files:
                if name.startswith("envelope."):
                    kept.setdefault(name[9:], []).append(z[name])
    assert kept["index"][0].tolist() == [0, 1] and kept["index"][1].tolist() == [2]
    assert len(kept["index"]) == 2  # chunks 0 and 1 hold runs 0-2; chunk 2 records none
    loop = jaxftc.build(cfg.scenario)
    time, error, ok = envelope(loop, cfg.distribution, cfg.seed, 3, cfg.envelope_samples)
    np.testing.assert_array_equal(kept["time"][0], time)
    samples = cfg.scenario.n_steps // 2  # 500 steps: the largest divisor <= 500 // 200
    assert time.size == samples and time[1] - time[0] == pytest.approx(2e-3)
    for kind in ("nlga", "model"):
        got = np.concatenate(kept[f"error.{kind}"])
        assert got.shape == error[kind].shape == (3, samples)
        np.testing.assert_allclose(got, error[kind], rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(np.concatenate(kept[f"ok.{kind}"]), ok[kind])


def test_chunk_size_and_interruption_do_not_change_results(reference_dir, tmp_path):
    out = tmp_path / "resumed"
    cfg = _cfg(chunk=4)
    part = runner.run(cfg, out, progress=False, max_chunks=1)
    assert part["complete"] is False and len(list((out / "chunks").iterdir())) == 1
    assert cli.main(["--resume", str(out), "--no-progress"]) == 0
    a = report.read_csv(reference_dir / "runs.csv")
    b = report.read_csv(out / "runs.csv")
    for name, col in a.items():
        if name.endswith(".status"):
            np.testing.assert_array_equal(col, b[name])
        else:  # stated tolerance: 1e-12 relative (float64)
            np.testing.assert_allclose(b[name], col, rtol=1e-12, atol=0, err_msg=name)
    run = json.loads((out / "run.json").read_text())
    # 6 runs in chunks of at most 4: two chunks of 3 (balanced), one resumed
    assert run["resumed_chunks"] == 1 and run["runs_computed"] == 3 and run["chunk_size"] == 3


def test_figures_shared_with_another_process_are_each_drawn_once(reference_dir, tmp_path):
    """The tail of the default layout: another process draws figures from the chunks on disk,
    each figure claimed by one process. Here that process recorded the sensitivity figure and
    claimed the ageing one without finishing it (as if stopped): the sensitivity figure is not
    drawn again, the ageing one and the rest are drawn here, run.json lists all in order, who
    drew each, and the claims are gone."""
    out = tmp_path / "shared"
    shutil.copytree(reference_dir, out)  # every chunk on disk: only the tail runs
    for path in out.glob("*.png"):
        path.unlink()
    (out / "sensitivity.png").write_bytes(b"drawn by process 1")
    assert store.claim_figure(out, "sensitivity") and store.claim_figure(out, "ageing")
    record = {"figures": {"sensitivity": "sensitivity.png"}, "plots_s": 0.5, "process": 1}
    store.plots_record(out).write_text(json.dumps(record))
    alone_now = Processes(others=lambda: False, plots_elsewhere=True)
    runner.run(_cfg(chunk=2), out, resume=True, progress=False, processes=alone_now)
    run = json.loads((out / "run.json").read_text())
    names = [f"{n}.png" for n in report.FIGURES]
    assert run["plots"] == names and sorted(p.name for p in out.glob("*.png")) == sorted(names)
    assert (out / "sensitivity.png").read_bytes() == b"drawn by process 1"
    for name in names:
        assert name == "sensitivity.png" or (out / name).stat().st_size > 1000
    by = run["after_chunks"]["figures_by_process"]
    assert by == {n: 1 if n == "sensitivity" else 0 for n in report.FIGURES}
    assert run["after_chunks"]["plots_elsewhere_s"] == 0.5
    assert not list((out / "chunks").glob("plot-*")) and not store.plots_record(out).exists()
    # One process, no one to share with: every figure drawn here, the same list.
    assert json.loads((reference_dir / "run.json").read_text())["plots"] == names


def test_a_process_loads_the_program_the_first_one_compiled(reference_dir, tmp_path, monkeypatch):
    """The default layout's compile: a process other than the first traces and lowers the chunk
    program, waits for the first process's mark, only then compiles (from the persistent
    cache, in the command), and computes the same chunks as one process; stopped while it
    waits (the first process is gone), it has claimed nothing; once every chunk is done while
    it waits, it stops waiting and compiles nothing."""
    out = tmp_path / "other"
    shutil.copytree(reference_dir, out)
    for path in (out / "chunks").glob("c*.npz"):
        path.unlink()
    mark = store.compiled_mark(out)
    events, where = [], {"mark": mark}
    for name in ("lower", "compile"):
        original = getattr(Engine, name)

        def logged(self, original=original, name=name):
            events.append((name, where["mark"].exists()))
            return original(self)

        monkeypatch.setattr(Engine, name, logged)
    waited = []

    def check():
        waited.append(mark.exists())
        if len(waited) == 3:
            store.mark_compiled(out)  # the first process has compiled it

    assert runner.work(_cfg(chunk=2), out, check_interrupt=check, compiled_elsewhere=True) == 3
    assert events[:2] == [("lower", False), ("compile", True)] and waited[:3] == [False] * 3
    for k in range(3):
        with (
            np.load(store.chunk_path(out, k)) as got,
            np.load(store.chunk_path(reference_dir, k)) as want,
        ):
            assert got.files == want.files
            for name in want.files:  # the reference's chunks: in-process and another process
                np.testing.assert_allclose(got[name], want[name], rtol=1e-12, err_msg=name)

    def gone():
        raise KeyboardInterrupt

    again = tmp_path / "gone"
    store.claim(again, _cfg(chunk=2), resume=False)
    where["mark"], before = store.compiled_mark(again), len(events)
    with pytest.raises(KeyboardInterrupt):
        runner.work(_cfg(chunk=2), again, check_interrupt=gone, compiled_elsewhere=True)
    assert not list(again.glob("chunks/*.claim")) and not list(again.glob("chunks/*.npz"))
    assert events[before:] == [("lower", False)]  # not compiled

    # Every chunk done meanwhile (the first process then removes its mark): on to the plots.
    done, calls = tmp_path / "done", []
    store.claim(done, _cfg(chunk=2), resume=False)
    where["mark"], before = store.compiled_mark(done), len(events)

    def finished():
        calls.append(1)
        if len(calls) == 3:
            shutil.copytree(reference_dir / "chunks", done / "chunks", dirs_exist_ok=True)

    assert runner.work(_cfg(chunk=2), done, check_interrupt=finished, compiled_elsewhere=True) == 0
    assert events[before:] == [("lower", False)] and len(calls) == 3


def test_the_first_process_marks_its_compile_and_removes_the_mark_when_stopped(tmp_path):
    """The default layout's first process: once compiled, the mark is there for the others to
    load the program; stopped at its first check (a Ctrl-C during the compile), it leaves no
    mark and no chunk behind."""
    out, seen = tmp_path / "first", []

    def stop():  # a Ctrl-C that came during the compile: seen at the first check after it
        seen.append(store.compiled_mark(out).exists())
        if seen[-1]:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        runner.run(
            _cfg(chunk=2),
            out,
            progress=False,
            check_interrupt=stop,
            processes=Processes(compile_for_others=True),
        )
    assert seen[-1] and not any(seen[:-1])  # marked once compiled
    assert not store.compiled_mark(out).exists() and not list(out.glob("chunks/*"))


@pytest.mark.slow
def test_four_devices_give_the_same_runs(reference_dir, tmp_path):
    out = tmp_path / "four"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    cmd = [sys.executable, "-m", "montecarlo", "--runs", "6", "--chunk-size", "2"]
    cmd += ["--dtype", "float64", "--no-progress", "--out", str(out)] + SHORT
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    run = json.loads((out / "run.json").read_text())
    assert len(run["devices"]) == 4 and run["chunk_size"] == 4  # rounded up to the devices
    a = report.read_csv(reference_dir / "runs.csv")
    b = report.read_csv(out / "runs.csv")
    for name, col in a.items():
        if not name.endswith(".status"):
            np.testing.assert_allclose(b[name], col, rtol=1e-12, atol=0, err_msg=name)


def test_failures_are_frozen_flagged_and_left_out(tmp_path):
    inf = float("inf")
    cfg = _cfg(runs=8, chunk=8, state_limit=[inf, inf, 0.03, inf])
    loop = jaxftc.build(cfg.scenario)
    res = Engine(loop, cfg.distribution, cfg.seed, 8).run_chunk(0, 8)
    diverged = res.status == 1
    assert diverged.any() and (~diverged).any()
    # frozen at failure: the state never went far past the limit
    assert np.all(res.metrics["max_abs_excursion_run"][diverged] < 0.03 + 0.01)
    summary = report.summary(cfg, res)
    for j, c in enumerate(("none", "nlga", "model", "oracle")):
        entry = summary["compensators"][c]
        ok = res.status[:, j] == 0
        assert entry["diverged"] == int(diverged[:, j].sum())
        assert entry["failure_rate"] == pytest.approx(1 - ok.mean())
        if ok.any():
            assert entry["tracking_rmse"]["mean"] == pytest.approx(
                res.metrics["tracking_rmse"][ok, j].mean()
            )


def test_float32_within_one_percent_of_float64():
    means = {}
    for dtype in ("float32", "float64"):
        cfg = _cfg(runs=8, chunk=8, dtype=dtype, duration=2.0)
        loop = jaxftc.build(cfg.scenario)
        res = Engine(loop, cfg.distribution, cfg.seed, 8).run_chunk(0, 8)
        assert np.all(res.status == 0)
        means[dtype] = {m: res.metrics[m].astype(np.float64).mean(0) for m in res.metrics}
    for m in means["float64"]:
        np.testing.assert_allclose(means["float32"][m], means["float64"][m], rtol=0.01, err_msg=m)


def test_refuses_a_directory_holding_something_else(reference_dir, tmp_path, capsys):
    argv = ["--runs", "6", "--chunk-size", "2", "--no-progress"] + SHORT
    assert cli.main(argv + ["--seed", "1", "--out", str(reference_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a different configuration" in err[0]
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert cli.main(argv + ["--out", str(other)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (other / "notes.txt").read_text() == "mine"
    assert cli.main(["--resume", str(tmp_path / "nothing")]) == 2


BAD = [
    (
        ["--set", 'montecarlo.plant.cart_mass={family="uniform", low=1.2, high=0.8}'],
        "plant.cart_mass.low",
    ),
    (
        ["--set", 'montecarlo.initial.pole_angle={family="normal", mean=0, std=-1}'],
        "initial.pole_angle.std",
    ),
    (["--set", 'montecarlo.friction.coulomb={family="weibull"}'], "friction.coulomb.family"),
    (["--set", "montecarlo.cart_weight=1.0"], "montecarlo.cart_weight"),
    (["--runs", "0"], "--runs"),
    (["--set", "montecarlo.runs=-3"], "montecarlo.runs"),
    (["--chunk-size", "0"], "--chunk-size"),
    (["--set", "montecarlo.chunk_size=0"], "montecarlo.chunk_size"),
    (["--local-processes", "0"], "--local-processes"),
    (["--local-processes", "100000"], "--local-processes"),
    (["--local-processes", "2", "--process-id", "0"], "--local-processes"),
]


@pytest.mark.parametrize("argv, field", BAD)
def test_bad_input_is_one_line_and_exit_2(argv, field, tmp_path, capsys, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("the engine was reached with invalid input")

    monkeypatch.setattr(runner, "Engine", boom)
    assert cli.main(argv + ["--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxftc: error: ") and field in err[0], err
    assert not (tmp_path / "x").exists()


def test_python_dash_m_and_jaxftc_entry_point_exit_2(tmp_path):
    for cmd in (
        [sys.executable, "-m", "montecarlo", "--runs", "-1"],
        [sys.executable, "-m", "jaxftc", "montecarlo", "--chunk-size", "0"],
    ):
        proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


JAX_CACHE = ("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE")


@pytest.mark.slow
def test_compiled_programs_are_kept_for_the_next_run(tmp_path):
    """The persistent compilation cache: the first run writes its programs (the first process
    only), a second run of the same configuration reads them and gives the same runs."""
    cache = tmp_path / "cache"
    # A user's environment: none of the test session's JAX cache settings (conftest).
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS" and not k.startswith(JAX_CACHE)}
    env["JAXFTC_COMPILATION_CACHE"] = str(cache)
    cmd = [sys.executable, "-m", "montecarlo", "--runs", "4", "--chunk-size", "2", "--no-progress"]
    cmd += SHORT
    for name in ("first", "second"):
        proc = subprocess.run(
            cmd + ["--out", str(tmp_path / name)],
            env=env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr
        assert "Traceback" not in proc.stderr and "arning" not in proc.stderr, proc.stderr
        if name == "first":
            kept = sorted(p.name for p in cache.iterdir())
            assert kept, "nothing written to the cache"
    assert sorted(p.name for p in cache.iterdir()) == kept  # the second run added nothing
    a = (tmp_path / "first" / "runs.csv").read_text()
    assert a == (tmp_path / "second" / "runs.csv").read_text()


@pytest.mark.parametrize("value", ["off", "0", "", "no", "False"])
def test_the_compilation_cache_switched_off_leaves_jax_alone(value, monkeypatch, tmp_path):
    """``JAXFTC_COMPILATION_CACHE=off`` (or 0, empty, no, false): the command's cache step
    returns nothing and changes none of JAX's cache settings, so a run compiles and keeps
    nothing (the command calls this step before any computation)."""
    from jaxftc.cli.commandline import compilation_cache_dir, enable_compilation_cache

    names = ["jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs"]
    names += ["jax_persistent_cache_min_entry_size_bytes"]
    before = {n: getattr(jax.config, n) for n in names}
    monkeypatch.setenv("JAXFTC_COMPILATION_CACHE", value)
    monkeypatch.setenv("HOME", str(tmp_path))  # where a default cache would go
    assert compilation_cache_dir() is None
    assert enable_compilation_cache() is None and enable_compilation_cache(write=False) is None
    assert {n: getattr(jax.config, n) for n in names} == before
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setenv("JAXFTC_COMPILATION_CACHE", str(tmp_path / "on"))
    assert compilation_cache_dir() == tmp_path / "on"


def test_wilson_and_quantile_intervals_against_closed_forms():
    z = stats.Z95
    lo, hi = stats.wilson(0, 10)
    assert lo == 0 and hi == pytest.approx(z * z / (10 + z * z))
    lo, hi = stats.wilson(5, 10)  # symmetric about 1/2
    assert lo + hi == pytest.approx(1.0)
    # coverage of the order-statistic median interval on normal samples
    rng = np.random.default_rng(0)
    cover = [stats.quantile_ci(rng.normal(size=200), 0.5) for _ in range(400)]
    rate = np.mean([a <= 0 <= b for a, b in cover])
    assert 0.92 <= rate <= 0.99
    fit = stats.linear_fit(np.arange(10.0), 2 + 3 * np.arange(10.0))
    assert fit["slope"] == pytest.approx(3) and fit["intercept"] == pytest.approx(2)


@pytest.mark.parametrize("batch_bytes", [None, 3 * 500 * 8 * 7])
def test_batched_std_intervals_are_scipy_bootstrap_of_np_std_per_sample(batch_bytes, monkeypatch):
    """describe_many batches the std bootstraps of equal-size samples and uses a one-pass std:
    each interval is still scipy.stats.bootstrap of np.std on that sample alone (all 400
    resamples in one call), also when the memory bound splits the resamples into calls of 7
    (the three 500-run samples: 57 calls of 7 and one of 1)."""
    from scipy.stats import bootstrap

    if batch_bytes is not None:
        monkeypatch.setattr(stats, "BOOTSTRAP_BATCH_BYTES", batch_bytes)
    shapes = []
    one_pass = stats._std_last_axis

    def recorded(v, axis=-1):
        shapes.append(v.shape)
        return one_pass(v, axis)

    monkeypatch.setattr(stats, "_std_last_axis", recorded)
    rng = np.random.default_rng(3)
    samples = [rng.lognormal(-3, 0.3, size=500) for _ in range(3)] + [
        rng.normal(5, 0.1, size=200),  # another size: another batch; mean >> std
        np.full(7, 2.0),  # no spread: (0, 0)
        np.array([1.0]),  # one run: no interval
    ]
    got = stats.describe_many(samples)
    batched = list(shapes)
    for x, d in zip(samples, got, strict=True):
        alone = stats.describe(x)
        assert {k: v for k, v in d.items() if k != "std_ci"} == {
            k: v for k, v in alone.items() if k != "std_ci"
        }
        np.testing.assert_allclose(d["std_ci"], alone["std_ci"], rtol=1e-12, atol=0)
        if x.size < 2 or np.ptp(x) == 0:
            want = (0.0, 0.0) if x.size > 1 else (math.nan, math.nan)
            np.testing.assert_equal(d["std_ci"], want)
            continue
        ref = bootstrap(
            (x,),
            lambda v, axis: np.std(v, ddof=1, axis=axis),
            vectorized=True,
            n_resamples=400,
            method="percentile",
            rng=np.random.default_rng(0),
        ).confidence_interval
        np.testing.assert_allclose(d["std_ci"], (ref.low, ref.high), rtol=1e-12, atol=0)
        assert d["std_ci"][0] < np.std(x, ddof=1) < d["std_ci"][1]
        assert d["median"] == np.median(x) and d["p95"] == np.quantile(x, 0.95)
    resamples = [shape[1] for shape in batched if shape[-1] == 500]  # (samples, resamples, runs)
    assert sum(resamples) == 400
    assert max(resamples) == (7 if batch_bytes else 400)


def test_sin_cos_matches_numpy():
    for dtype, span, tol in ((np.float32, 1e4, 1.0), (np.float64, 1e6, 6.0)):
        x = np.linspace(-span, span, 200_001).astype(dtype)
        s, c = jax.jit(plant.sin_cos)(x)
        eps = np.finfo(dtype).eps
        ref = x.astype(np.float64)
        assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(ref))) <= tol * eps
        assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(ref))) <= tol * eps
    ds, dc = (
        jax.grad(lambda v: plant.sin_cos(v)[0])(0.7),
        jax.grad(lambda v: plant.sin_cos(v)[1])(0.7),
    )
    assert float(ds) == pytest.approx(math.cos(0.7), rel=1e-15)
    assert float(dc) == pytest.approx(-math.sin(0.7), rel=1e-15)


def test_per_step_noise_stream_statistics():
    loop = jaxftc.build(
        jaxftc.Scenario().with_overrides({"simulation.duration": 4.0, "compensator.switch_on": 1.0})
    )
    loop = loop.with_config(noise_stream="per_step")
    traj, _ = jax.jit(jaxftc.rollout)(loop, jax.random.key(5))
    noise = np.asarray(traj.measured_state - traj.state)
    np.testing.assert_allclose(noise.std(axis=0), [1e-4, 1e-2, 1e-3, 1e-2], rtol=0.05)
    assert np.asarray(traj.disturbance).std() == pytest.approx(5e-3, rel=0.05)
    lag1 = np.corrcoef(noise[1:, 1], noise[:-1, 1])[0, 1]
    assert abs(lag1) < 0.05  # white
    with pytest.raises(ValueError, match="noise_stream"):
        loop.with_config(noise_stream="pink")


def test_local_process_command_line_is_the_stored_run():
    from jaxftc.cli.commandline import ArgumentParser

    parser = ArgumentParser(prog="montecarlo")
    cli.add_arguments(parser)
    child = cli.worker_argv("some/dir", 3)
    assert child[:3] == [sys.executable, "-m", "montecarlo"]
    again = parser.parse_args(child[3:])
    # It reads the configuration the first process stored, quietly, as worker 3, and starts
    # no processes of its own.
    assert again.resume == "some/dir" and again.worker == 3 and again.no_progress
    assert not again.json and again.local_processes is None and again.coordinator is None
    assert not (again.config or again.overrides or again.runs or again.out)


def test_sensitivity_labels_say_what_a_factor_is_relative_to():
    from montecarlo.report import factor_label

    # jaxftc.distribution: plant parameters are drawn around the nominal model's value, the
    # friction coefficients and noise levels around the scenario's own.
    assert factor_label("plant.cart_mass", True) == "x nominal"
    assert factor_label("nominal.cart_mass", True) == "x nominal"
    assert factor_label("friction.coulomb", True) == "x scenario value"
    assert factor_label("noise_std", True) == "x scenario value"
    assert factor_label("friction_scale", True) == "factor"
    assert factor_label("friction.coulomb", False) == "value"
    # ... and a sampled loop holds exactly that: value = draw x its label's reference.
    import jax

    import jaxftc
    from jaxftc.distribution import Distribution, sample

    s = jaxftc.Scenario().with_overrides({"plant.cart_mass": 1.3, "friction.coulomb": 0.3})
    loop = jaxftc.build(s)
    dist = Distribution.from_table(
        {
            "plant.cart_mass": {"family": "uniform", "low": 0.5, "high": 0.6},
            "friction.coulomb": {"family": "uniform", "low": 2.0, "high": 2.1},
        },
        plant=s.plant_model,
    )
    drawn, draws = sample(dist, loop, jax.random.key(0))
    p, q = drawn.params, loop.params
    assert float(p.plant.cart_mass) == float(draws["plant.cart_mass"] * q.nominal.cart_mass)
    assert float(p.friction.coulomb) == float(draws["friction.coulomb"] * q.friction.coulomb)
