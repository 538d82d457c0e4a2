"""Tuning: parameter mapping, settings, objective, gradient, optimiser, grid.

References: ``jaxftc.build`` of the overridden scenario (the mapping), trajectories of
``jaxftc.rollout`` reduced in NumPy (the objective), central finite differences in float64 (the
gradient), closed-form minimisers (the optimiser), brute force (the grid).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from jaxftc import Scenario, ScenarioError
from jaxftc.distribution import Distribution, sample
from jaxftc.estimators import names as estimator_names
from jaxftc.rollout import estimator_gains
from tuning import grid as grid_mod
from tuning import objective as obj
from tuning.config import TuningConfig
from tuning.optimize import minimize, projected_gradient
from tuning.parameters import TUNABLE, canonical, resolve, scenario_value, tunable
from tuning.setting import monte_carlo_setting

SHORT = {"simulation.duration": 1.0, "compensator.switch_on": 0.5}


def _leaves(loop):
    return jax.tree.leaves(loop.params)


def _same_loop(a, b):
    assert a.config == b.config
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=0)


# -- parameters ---------------------------------------------------------------------------------


@pytest.mark.parametrize("explicit_model", [False, True])
def test_every_tunable_name_writes_what_build_derives(explicit_model):
    # The rival estimators' derived gains given explicitly: they are resolved once at build,
    # from the scenario, and a tuned parameter does not re-derive them (a tuner moving the
    # plant's friction must not retune an estimator designed on the nominal values).
    base = {"filter.max_covariance": 1e6, "friction.static": 0.4}
    for name, gains in estimator_gains(Scenario()).items():
        base |= {f"{name}.{k}": v for k, v in gains.items()}
    if explicit_model:  # the model-based compensator no longer follows filter/friction
        base |= {
            "compensator.model_coulomb": 0.3,
            "compensator.model_viscous": 0.5,
            "compensator.model_bandwidth": 7.0,
        }
    s = Scenario().with_overrides(base)
    loop = jaxftc.build(s)
    rivals = [n for n in tunable(s) if n.split(".")[0] in estimator_names()]
    for name in [*TUNABLE, *(n for n in rivals if scenario_value(s, n) > 0)]:
        value = 1.37 * scenario_value(s, name)
        ps = resolve(s, [name], {name: (value / 10, value * 10)})
        _same_loop(
            ps.apply(loop, jnp.asarray([value])), jaxftc.build(s.with_overrides({name: value}))
        )


def test_tuning_a_follower_and_its_leader_together():
    s = Scenario()
    ps = resolve(s, ["filter.lam", "compensator.model_bandwidth"])
    got = ps.apply(jaxftc.build(s), jnp.asarray([20.0, 5.0]))
    want = jaxftc.build(
        s.with_overrides({"filter.bandwidth": 20.0, "compensator.model_bandwidth": 5.0})
    )
    _same_loop(got, want)


def test_aliases_defaults_and_bounds():
    assert canonical("filter.beta") == "filter.forgetting_factor"
    assert canonical("filter.lam") == "filter.bandwidth"
    ps = resolve(Scenario(), ["filter.beta", "filter.lam"], {"filter.lam": (2.0, 50.0)})
    assert ps.names == ("filter.forgetting_factor", "filter.bandwidth")
    np.testing.assert_allclose(ps.initial, [12.0, 8.8])
    assert (ps.parameters[0].low, ps.parameters[0].high) == pytest.approx((1.2, 120.0))
    assert (ps.parameters[1].low, ps.parameters[1].high) == (2.0, 50.0)
    # a start outside the box is projected into it
    ps = resolve(Scenario(), ["filter.beta"], {"filter.beta": (20.0, 40.0)})
    assert ps.initial[0] == 20.0


@pytest.mark.parametrize(
    "names, bounds, match",
    [
        (["filter.foo"], None, r"unknown parameter 'filter.foo' \(allowed: filter.forg"),
        (["controller.gain"], None, r"unknown parameter 'controller.gain'"),
        (["controller.state_weight[7]"], None, r"unknown parameter 'controller.state_weight\[7\]'"),
        (["friction.smoothing"], None, "set tuning.smoothing"),
        (["filter.max_covariance"], None, "must be finite and > 0"),
        (["filter.beta", "filter.forgetting_factor"], None, "appears twice"),
        ([], None, "non-empty list"),
        (["filter.beta"], {"filter.beta": (100.0, 1.0)}, "inverted"),
        (["filter.beta"], {"filter.beta": (5.0, 5.0)}, "inverted"),
        (["filter.beta"], {"filter.beta": (0.0, 5.0)}, "low must be > 0"),
        (["filter.beta"], {"filter.beta": (1.0, float("inf"))}, "must be finite"),
        (["filter.beta"], {"filter.lam": (1.0, 5.0)}, r"lam = \[1.0, 5.0\]: not a tuned parameter"),
        (["filter.beta"], {"filter.beta": (1.0,)}, "must be"),
    ],
)
def test_bad_parameters_are_one_line_errors(names, bounds, match):
    with pytest.raises(ScenarioError, match=match) as e:
        resolve(Scenario(), names, bounds)
    assert "\n" not in str(e.value)


def test_a_plant_parameter_the_distribution_overwrites_is_refused():
    dist = Distribution()
    with pytest.raises(ScenarioError, match="overwritten by the distribution"):
        resolve(Scenario(), ["plant.cart_mass"], distribution=dist)
    resolve(
        Scenario(),
        ["plant.cart_mass"],
        distribution=dist.replace(**{"plant.cart_mass": {"family": "scenario"}}),
    )
    resolve(Scenario(), ["friction.viscous"], distribution=dist)  # relative draws: fine
    absolute = dist.replace(
        **{"friction.viscous": {"family": "uniform", "low": 0.5, "high": 1.0, "relative": False}}
    )
    with pytest.raises(ScenarioError, match="absolute terms"):
        resolve(Scenario(), ["friction.viscous"], distribution=absolute)


# -- the Monte Carlo setting -------------------------------------------------------------------


@pytest.mark.parametrize(
    "table",
    [
        None,
        {"runs": 10, "seed": 4, "chunk_size": 8, "envelope_runs": 2, "envelope_samples": 3},
        {"duration": 40, "switch_on": 20, "state_limit": [2, "inf", "inf", "inf"]},
        {
            "friction": {"coulomb": {"family": "lognormal", "median": 1.2, "sigma": 0.3}},
            "plant.pole_length": 1.05,
        },
    ],
)
def test_the_runs_are_those_of_jaxftc_montecarlo(table):
    montecarlo = pytest.importorskip("montecarlo")
    if table and "state_limit" in table:
        table = table | {"state_limit": [float(v) for v in table["state_limit"]]}
    s = Scenario().with_overrides({"filter.bandwidth": 9.0})
    ours, dist = monte_carlo_setting(s, table)
    theirs = montecarlo.from_tables(s, table)
    assert dist == theirs.distribution
    assert ours.with_overrides({"simulation.seed": theirs.seed}) == theirs.scenario


@pytest.mark.parametrize(
    "table, match",
    [
        ({"duration": 0}, r"montecarlo.duration = 0.0: must be > 0"),
        ({"switch_on": -1}, r"montecarlo.switch_on = -1.0: must be >= 0"),
        ({"state_limit": "big"}, r"montecarlo.state_limit = 'big'"),
        (
            {"state_limit": [1.0, 2.0]},
            r"montecarlo.state_limit = \[1.0, 2.0\]: must be a list of 4",
        ),
        ({"masss": 1.0}, r"montecarlo.masss: unknown parameter"),
    ],
)
def test_bad_monte_carlo_settings(table, match):
    with pytest.raises(ScenarioError, match=match):
        monte_carlo_setting(Scenario(), table)


# -- settings -----------------------------------------------------------------------------------


def test_settings_defaults_and_round_trip():
    cfg = TuningConfig.from_table({})
    assert cfg == TuningConfig()
    assert cfg.weights == (1.0, 0.0, 0.0, 0.0)
    assert (cfg.seed, cfg.heldout_root, cfg.batch, cfg.heldout_batch) == (0, 1, 64, 64)
    table = {
        "params": "filter.beta, filter.lam",
        "objective": "friction_estimate=1,tracking=10",
        "bounds": {"filter.beta": [1, 100]},
        "steps": 5.0,
    }
    cfg = TuningConfig.from_table(table)
    assert cfg.params == ("filter.beta", "filter.lam")
    assert cfg.weights == (1.0, 10.0, 0.0, 0.0)
    assert cfg.steps == 5
    assert TuningConfig.from_table(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    "table, match",
    [
        ({"steps": 0}, r"tuning.steps = 0: must be an integer >= 1"),
        ({"steps": -2}, r"tuning.steps = -2"),
        ({"steps": 2.5}, r"tuning.steps = 2.5"),
        ({"learning_rate": 0.0}, r"tuning.learning_rate = 0.0: must be > 0"),
        ({"learning_rate": -0.1}, r"tuning.learning_rate = -0.1"),
        ({"learning_rate": "fast"}, r"tuning.learning_rate = 'fast'"),
        ({"batch": 0}, r"tuning.batch = 0"),
        ({"grid": 1}, r"tuning.grid = 1"),
        ({"smoothing": 0.0}, r"tuning.smoothing = 0.0: must be > 0"),
        ({"clip_norm": -1.0}, r"tuning.clip_norm"),
        ({"schedule": "linear"}, r"tuning.schedule = 'linear': must be one of constant, cosine"),
        ({"objective": "speed"}, r"unknown term 'speed'"),
        ({"objective": {"tracking": -1}}, r"tuning.objective.tracking = -1"),
        ({"objective": {"tracking": 0}}, r"at least one weight must be > 0"),
        ({"seed": 3, "heldout_seed": 3}, r"tuning.heldout_seed = 3: must differ from tuning.seed"),
        ({"bounds": [1, 2]}, r"tuning.bounds = \[1, 2\]"),
        ({"remat": "yes"}, r"tuning.remat = 'yes': must be true or false"),
        ({"stepz": 3}, r"unknown key 'tuning.stepz'"),
    ],
)
def test_bad_settings_are_one_line_errors(table, match):
    with pytest.raises(ScenarioError, match=match) as e:
        TuningConfig.from_table(table)
    assert "\n" not in str(e.value)


# -- objective ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short():
    s = Scenario().with_overrides(SHORT | {"friction.smoothing": 1e-3})
    return s, jaxftc.build(s)


@pytest.mark.slow
def test_objective_matches_trajectories_reduced_in_numpy(short):
    s, loop = short
    dist = Distribution()
    ps = resolve(s, ["filter.beta", "filter.lam"], distribution=dist)
    weights = (1.0, 2.0, 3.0, 4.0)
    o = obj.Objective(ps, weights, dist, remat=False)
    values = jnp.asarray([15.0, 11.0])
    j, _ = obj.evaluate(o, values, loop, obj.run_keys(7, 2))
    per_run = []
    start, stop = s.window
    for i in range(2):  # the keys of jaxftc montecarlo's run i of root seed 7
        key = jax.random.fold_in(jax.random.key(7), i)
        draw_key, noise_key = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)
        run, _ = sample(dist, ps.apply(loop, values), draw_key)
        traj, _ = jaxftc.rollout(run, noise_key)
        t = np.asarray(traj.time)
        w = (t >= start) & (t < stop)
        fe = np.asarray(traj.friction_estimate - traj.friction)[w]
        tr = np.asarray(traj.state[:, 0] - traj.reference)[w]
        u = np.asarray(traj.control)[w]
        applied = np.asarray(traj.estimate - traj.friction)[w]
        per_run.append([np.mean(fe**2), np.mean(tr**2), np.mean(u**2), np.mean(applied**2)])
    want = float(np.dot(weights, np.mean(per_run, axis=0)))
    assert float(j) == pytest.approx(want, rel=1e-10)


@pytest.mark.slow
def test_common_random_numbers(short):
    s, loop = short
    dist = Distribution()
    ps = resolve(s, ["filter.beta", "filter.lam"], distribution=dist)
    o = obj.Objective(ps, (1.0, 0.0, 0.0, 0.0), dist)
    values = jnp.asarray(ps.initial)
    keys = obj.run_keys(0, 3)
    j1, m1 = obj.evaluate(o, values, loop, keys)
    j2, _ = obj.evaluate(o, values, loop, keys)
    assert float(j1) == float(j2)  # same seeds, same draws: a deterministic function
    assert len(set(np.asarray(m1.friction_estimate_rmse).tolist())) == 3  # runs differ
    j3, _ = obj.evaluate(o, values, loop, obj.run_keys(5, 3))
    assert float(j3) != float(j1)


@pytest.mark.slow
def test_gradient_of_the_full_objective_equals_central_differences():
    """float64, smooth friction, the default distribution, two runs of 3 s (through the
    switch-on at 1.5 s): AD through rollout + sampling vs central differences in log space."""
    s = Scenario().with_overrides(
        {"simulation.duration": 3.0, "compensator.switch_on": 1.5, "friction.smoothing": 1e-3}
    )
    loop = jaxftc.build(s)
    dist = Distribution()
    ps = resolve(s, ["filter.beta", "filter.lam", "friction.viscous"], distribution=dist)
    o = obj.Objective(ps, (1.0, 0.5, 0.01, 0.0), dist, remat=True)
    keys = obj.run_keys(0, 2)
    z = jnp.log(jnp.asarray([20.0, 14.0, 0.7]))
    j, g = obj.value_and_grad(z, o, loop, keys)
    f = jax.jit(lambda z: obj.loss(z, o, loop, keys))
    assert float(f(z)) == pytest.approx(float(j), rel=1e-13)
    h = 1e-4
    fd = np.array([(f(z + h * e) - f(z - h * e)) / (2 * h) for e in jnp.eye(3)])
    assert np.all(np.abs(np.asarray(g)) > 1e-6)
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6)


def test_a_failed_run_makes_the_objective_nan(short):
    s, _ = short
    inf = float("inf")
    loop = jaxftc.build(s.with_overrides({"simulation.state_limit": [1e-6, inf, inf, inf]}))
    ps = resolve(s, ["filter.beta"])
    o = obj.Objective(ps, (1.0, 0.0, 0.0, 0.0), None)
    loop = loop.replace(initial_state=jnp.asarray([0.1, 0.0, 0.0, 0.0]))
    j, m = obj.evaluate(o, jnp.asarray(ps.initial), loop, obj.run_keys(0, 1))
    assert bool(m.diverged[0]) and np.isnan(float(j))


# -- optimiser and grid -------------------------------------------------------------------------


def _quadratic(target):
    target = np.asarray(target)

    def f(z):
        z = np.asarray(z)
        return 1.0 + np.sum((z - target) ** 2), 2.0 * (z - target)

    return f


def test_minimize_finds_an_interior_optimum():
    # Adam settles to within about the final learning rate (here 0.1 / 10) of the optimum.
    cfg = TuningConfig(
        steps=300, learning_rate=0.1, tolerance=1e-10, patience=20, gradient_tolerance=0.0
    )
    res = minimize(_quadratic([1.0, -0.5]), np.zeros(2), -3 * np.ones(2), 3 * np.ones(2), cfg)
    np.testing.assert_allclose(res.log_values, [1.0, -0.5], atol=0.02)
    assert res.loss == pytest.approx(1.0, abs=5e-4)
    assert res.history[0].loss == pytest.approx(2.25)
    assert res.loss == min(s.loss for s in res.history)


def test_minimize_respects_the_box_and_stops_at_a_corner():
    cfg = TuningConfig(steps=500, learning_rate=0.2, schedule="constant")
    res = minimize(_quadratic([5.0, -5.0]), np.zeros(2), -np.ones(2), np.ones(2), cfg)
    assert all(np.all(np.abs(s.log_values) <= 1.0) for s in res.history)
    np.testing.assert_allclose(res.log_values, [1.0, -1.0])
    assert res.converged and "projected gradient below" in res.reason
    pg = projected_gradient(np.array([1.0, 0.0]), np.array([-1.0, 1.0]), -1, 1)
    np.testing.assert_array_equal(pg, [0.0, 1.0])


def test_minimize_undoes_steps_onto_a_non_finite_objective():
    base = _quadratic([2.0])

    def f(z):
        if np.asarray(z)[0] > 0.5:  # a region where "a run fails"
            return np.nan, np.array([np.nan])
        return base(z)

    cfg = TuningConfig(steps=50, learning_rate=0.4, schedule="constant", patience=5)
    res = minimize(f, np.zeros(1), -3 * np.ones(1), 3 * np.ones(1), cfg)
    assert any(not s.accepted for s in res.history)
    assert np.isfinite(res.loss) and res.log_values[0] <= 0.5


def test_minimize_stops_on_convergence_before_the_step_limit():
    cfg = TuningConfig(
        steps=1000, learning_rate=0.05, tolerance=1e-3, patience=5, gradient_tolerance=0.0
    )
    res = minimize(_quadratic([0.3]), np.zeros(1), -np.ones(1), np.ones(1), cfg)
    assert res.converged and "improved by <" in res.reason and res.history[-1].step < 1000
    # J / J0 = (1 + (z - 0.3)^2) / 1.09: the gradient test stops where |2 (z - 0.3)| / 1.09 < tol
    cfg = TuningConfig(steps=1000, learning_rate=0.05, gradient_tolerance=0.05, tolerance=0.0)
    res = minimize(_quadratic([0.3]), np.zeros(1), -np.ones(1), np.ones(1), cfg)
    last = res.history[-1]
    assert "projected gradient below" in res.reason
    assert last.projected_grad_norm < 0.05 and abs(2 * (last.log_values[0] - 0.3)) / 1.09 < 0.05


def test_grid_search_is_brute_force_on_log_spaced_axes():
    ps = resolve(Scenario(), ["filter.beta", "filter.lam", "filter.initial_covariance"])

    def f(v):
        return (np.log(v[0] / 30.0)) ** 2 + 2 * (np.log(v[1] / 20.0)) ** 2 + v[2]

    g = grid_mod.search(f, ps, 5, np.array([0.0, 0.0, 0.5]))
    np.testing.assert_allclose(g.axes[0], np.geomspace(1.2, 120.0, 5))
    brute = np.array([[f(np.array([b, lam, 0.5])) for lam in g.axes[1]] for b in g.axes[0]])
    np.testing.assert_allclose(g.loss, brute)
    i, k = np.unravel_index(np.argmin(brute), brute.shape)
    np.testing.assert_allclose(g.best_values, [g.axes[0][i], g.axes[1][k], 0.5])
    assert g.best_loss == brute.min()


@pytest.mark.slow
def test_tune_ends_on_the_best_point_it_evaluated(tmp_path):
    """A step budget that stops the optimiser far from the optimum: the grid's best point has
    a lower training objective, so it is the result (tuned.json, tuned.toml), and the
    optimiser's point is reported beside it with its held-out objective."""
    import json

    import tuning

    s = Scenario().with_overrides(
        {"simulation.duration": 2.0, "compensator.switch_on": 0.5, "filter.forgetting_factor": 1.0}
    )
    run_scenario, dist = tuning.monte_carlo_setting(s, {"duration": 2.0})
    config = tuning.TuningConfig(
        params=("filter.forgetting_factor",),
        bounds=(("filter.forgetting_factor", 0.5, 60.0),),
        steps=1,
        learning_rate=1e-3,
        batch=2,
        heldout_batch=2,
        grid=5,
    )
    report = tuning.tune(run_scenario, config, dist, out=tmp_path, log=None)
    grid, chosen = report["grid"], report["chosen"]
    best = min(grid["best_objective"], chosen["gradient_training_objective"])
    assert chosen["training_objective"] == best
    assert grid["best_objective"] < chosen["gradient_training_objective"]  # the case at hand
    assert chosen["from"] == "grid" and report["tuned"] == grid["best"]
    assert "gradient_heldout_exact" in chosen
    toml = (tmp_path / "tuned.toml").read_text()
    assert f"forgetting_factor = {grid['best']['filter.forgetting_factor']!r}" in toml
    assert json.loads((tmp_path / "tuned.json").read_text())["tuned"] == grid["best"]
