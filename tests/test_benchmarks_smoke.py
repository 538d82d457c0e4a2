"""The benchmark baselines (benchmarks/baselines.py) are independent implementations of the
filter and the closed loop, written from docs/model.md: they must agree with jaxftc on a tiny case.
That makes them a cross-check of jaxftc as well as a fair speed reference. The benchmark
harness starts its pinned workers as documented, and the committed results are what the kept
scripts render."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from benchmarks import baselines as bl
from benchmarks import harness as h
from jaxftc import adaptive_filter as af

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow


def _scenario(n, **extra):
    over = {
        "simulation.duration": n * 1e-3,
        "compensator.switch_on": 0.05,
        "simulation.dtype": "float64",
    }
    over.update(extra)
    return jaxftc.Scenario().with_overrides(over)


def test_filter_numpy_and_python_equal_jaxftc():
    rng = np.random.default_rng(0)
    n, batch = 400, 3
    y = 0.05 * np.sin(np.arange(n)[:, None] * 0.01 + np.arange(batch)) + 1e-3 * rng.normal(
        size=(n, batch)
    )
    m1 = np.full((n, batch), 1 / 1.1)
    m2 = rng.normal(size=(n, batch)) * 0.1
    params = af.FilterParams(*(jnp.asarray(v, jnp.float64) for v in (12.0, 8.8, 1.0, 50.0)))
    est = np.asarray(
        jax.vmap(lambda a, b, c: af.run(params, a, b, c, 1e-3)[0], in_axes=1, out_axes=1)(y, m1, m2)
    )
    assert np.max(np.abs(est)) > 1e-3  # the estimate moves
    ref = bl.numpy_filter_run(params, y, m1, m2, 1e-3)
    np.testing.assert_allclose(ref, est, rtol=0, atol=1e-12)
    py = bl.python_filter_run(params, y[:, 1], m1[:, 1], m2[:, 1], 1e-3)
    np.testing.assert_allclose(py, est[:, 1], rtol=0, atol=1e-12)


def test_filter_numpy_float32_stays_float32():
    params = af.FilterParams(*(jnp.asarray(v, jnp.float32) for v in (12.0, 8.8, 1.0, np.inf)))
    y = np.ones((10, 2), np.float32)
    out = bl.numpy_filter_run(params, y, y, y, 1e-3)
    assert out.dtype == np.float32


@pytest.fixture(scope="module")
def recorded():
    n, batch = 300, 2
    loop = jaxftc.build(_scenario(n, **{"initial.state": [0.05, 0.0, 0.02, 0.0]}))
    keys = jax.random.split(jax.random.key(3), batch)
    traj, met = jax.jit(jax.vmap(jaxftc.rollout, in_axes=(None, 0)))(loop, keys)
    return loop, traj, met


def test_numpy_closed_loop_equals_jaxftc(recorded):
    loop, traj, met = recorded
    noise, torque = bl.realisation(traj)
    c = bl.loop_constants(loop)
    m, rec = bl.numpy_closed_loop(c, 2, bl.noise_from_arrays(noise, torque), record=True)
    state = np.transpose(rec["state"], (2, 0, 1))
    assert np.ptp(np.asarray(traj.state)[..., 0]) > 1e-3  # the cart moves
    np.testing.assert_allclose(state, traj.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec["control"].T, traj.control, rtol=0, atol=1e-11)
    np.testing.assert_allclose(
        rec["friction_estimate"].T, traj.friction_estimate, rtol=0, atol=1e-11
    )
    for k in ("tracking_rmse", "friction_estimate_rmse", "control_effort", "max_abs_excursion"):
        np.testing.assert_allclose(m[k], getattr(met, k), rtol=1e-11, atol=1e-14)


def test_python_control_discrete_equals_jaxftc(recorded):
    loop, traj, _ = recorded
    noise, torque = bl.realisation(traj)
    c = bl.loop_constants(loop)
    _, xs, fh = bl.python_control_discrete(c, noise[1], torque[1])
    np.testing.assert_allclose(xs, traj.state[1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fh, traj.friction_estimate[1], rtol=0, atol=1e-11)


def test_python_control_continuous_matches_rk4_on_smooth_loop():
    n = 150
    loop = jaxftc.build(
        _scenario(
            n,
            **{
                "friction.smoothing": 1e-2,
                "noise.state_std": [0.0, 0.0, 0.0, 0.0],
                "disturbance.std": 0.0,
                "initial.state": [0.05, 0.0, 0.02, 0.0],
            },
        )
    )
    traj, _ = jax.jit(jaxftc.rollout)(loop, jax.random.key(0))
    c = bl.loop_constants(loop)
    _, xs, _ = bl.python_control_continuous(c, np.zeros((n, 4)), np.zeros(n))
    ref = np.asarray(traj.state)
    assert np.max(np.abs(ref[:, 2])) > 1e-3
    # RK4 at 1 ms against an adaptive solver at rtol 1e-6: the same ODE to well below 1e-7.
    np.testing.assert_allclose(xs, ref, rtol=0, atol=1e-7)


def test_baseline_rejects_unsupported_loop():
    loop = jaxftc.build(_scenario(100, **{"reference.kind": "sine"}))
    with pytest.raises(ValueError, match="sawtooth"):
        bl.loop_constants(loop)


def test_slopes_and_interleaved_ratios():
    from benchmarks import scaling

    s = scaling.slopes([1, 2, 4, 8], [3.0, 6.0, 12.0, 24.0])
    assert s["upper_half"] == pytest.approx(1.0)
    assert s["local"] == pytest.approx([1.0, 1.0, 1.0])
    # Per-round rates 10/20/50 (a) and 10/10/100 (b), one round faster on both sides:
    # the ratio is the median of the rounds' ratios (1, 2, 0.5), not the ratio of the medians.
    times = {"a": [1.0, 0.5, 0.2], "b": [1.0, 1.0, 0.1]}
    rate, ratio = h.rates(times, {"a": 10, "b": 10}, "b")
    assert rate == {"a": 20.0, "b": 10.0}
    assert ratio == {"a": 1.0}
    assert h.median([3.0, 1.0, 2.0, 10.0]) == 2.5


def test_options_quick_output_and_bad_repeats(capsys):
    p = h.parser("x", "small")
    args = h.parse(p, ["--quick"])
    assert args.out == h.QUICK_OUT and args.repeats == 3
    assert h.parse(p, []).out == h.DEFAULT_OUT
    with pytest.raises(SystemExit) as e:
        h.parse(p, ["--repeats", "0"])
    assert e.value.code == 2
    assert "--repeats = 0: must be at least 1" in capsys.readouterr().err


def test_huge_pages_mode_adds_the_tunable_to_the_commands_flags(monkeypatch):
    # The filter benchmark's huge-pages worker: commands' XLA flags, and glibc's hugetlb tunable
    # appended to the user's own tunables (colon-separated), which it must not drop.
    from benchmarks import filter_throughput as ft

    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")
    env = ft.mode_env("huge-pages", 2)
    assert env["XLA_FLAGS"] == ft.mode_env("commands", 2)["XLA_FLAGS"]
    assert env["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    monkeypatch.delenv("GLIBC_TUNABLES")
    assert ft.mode_env("huge-pages", 2)["GLIBC_TUNABLES"] == "glibc.malloc.hugetlb=1"
    assert "GLIBC_TUNABLES" not in ft.mode_env("commands", 2)
    assert ft.huge_pages_in_use()["glibc_tunables"] == ""
    assert h.worker_env("one-core", 8)["XLA_FLAGS"] == "--xla_force_host_platform_device_count=1"


def test_pinned_worker_runs_the_script_in_a_fresh_process():
    # `python -m benchmarks.scaling --worker ...` from the repository root, pinned to one CPU
    # with one XLA device: the sweep's rows and the worker's own provenance come back.
    res = h.run_worker(
        "scaling",
        dict(sweep="horizon", sizes=[20, 40], fixed=2, repeats=1),
        h.worker_env("one-core", 4),
        pin=True,
    )
    assert [r["n_steps"] for r in res["rows"]] == [20, 40]
    assert all(r["seconds"] > 0 and r["temp_bytes"] >= 0 for r in res["rows"])
    prov = res["provenance"]
    assert prov["cpus_allowed"] == 1 and prov["devices"] == ["cpu:0"]
    assert "device_count=1" in prov["xla_flags"]


@pytest.mark.parametrize(
    "name", ["closed_loop_throughput", "filter_throughput", "montecarlo_throughput", "scaling"]
)
def test_committed_results_are_what_the_scripts_render(name):
    import importlib

    script = importlib.import_module(f"benchmarks.{name}")
    payload = json.loads((h.DEFAULT_OUT / f"{name}.json").read_text())
    assert payload["benchmark"] == name and not payload["quick"]
    markdown = script.report(payload)[0]
    assert (h.DEFAULT_OUT / f"{name}.md").read_text() == markdown.rstrip() + "\n"
