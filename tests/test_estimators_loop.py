"""The rival estimators inside the closed loop, on every plant: wiring (the loop's estimate is
the estimator run on the loop's own recorded channel), effect (each compensates), the NLGA loop
untouched by them, derived default gains against their rules computed here independently,
gradients through the loop against finite differences, the channel check, the scenario
sections, and the Monte Carlo's compensator list."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxftc
from jaxftc import estimators, plants
from jaxftc.compensators import RIVALS, selectors
from jaxftc.rollout import decoupled_output, estimator_gains, rollout, rollout_metrics

KINDS = ("none", "nlga", *RIVALS)


def short(plant: str, **extra):
    """A short noisy run: 6 s, compensation from 2 s, metrics over [3, 6) s."""
    overrides = {
        "simulation.duration": 6.0,
        "compensator.switch_on": 2.0,
        "metrics.window_start": 3.0,
    }
    overrides.update(extra)
    return jaxftc.default_scenario(plant).with_overrides(overrides)


@pytest.fixture(scope="module", params=plants.names())
def batch(request):
    """Every kind of KINDS on one plant's short run, one compiled program (vmap over the
    selectors), recorded."""
    loop = jaxftc.build(short(request.param)).with_estimators(RIVALS)
    hots = selectors(KINDS, loop.params.sample_time.dtype)
    key = jax.random.key(3)

    @jax.jit
    def run(hot):
        return rollout(loop.replace(compensator=hot), key)

    traj, metrics = jax.vmap(run)(hots)
    return request.param, loop, jax.tree.map(np.asarray, traj), jax.tree.map(np.asarray, metrics)


def test_every_rival_compensates_on_every_plant(batch):
    """Each rival estimator lowers the tracking RMSE below no compensation, and its estimate is
    informative: its error RMS is below 0.7 x the friction's own RMS (the error of the
    estimate 0, which is what ``none`` applies)."""
    plant, _, _, m = batch
    i = {k: j for j, k in enumerate(KINDS)}
    assert not np.any(m.nonfinite | m.diverged), plant
    friction_rms = m.compensator_estimate_rmse[i["none"]]
    for kind in RIVALS:
        j = i[kind]
        assert m.tracking_rmse[j] < m.tracking_rmse[i["none"]], (plant, kind)
        assert m.compensator_estimate_rmse[j] < 0.7 * friction_rms, (plant, kind)
    # Under nlga the applied estimate is the NLGA filter's: the two metrics are one number.
    assert m.compensator_estimate_rmse[i["nlga"]] == m.friction_estimate_rmse[i["nlga"]]


def test_loop_estimate_is_the_estimator_on_the_recorded_channel(batch):
    """Recompute y, M1, M2 from the recorded measured state and input with the plant's NLGA
    design, run each estimator on its own (Estimator.run): it reproduces the loop's estimate
    sample by sample (the loop reads the estimate before the sample's update)."""
    plant, loop, traj, _ = batch
    model = loop.config.plant
    out = decoupled_output(model)
    nominal = loop.params.nominal
    for kind in RIVALS:
        j = KINDS.index(kind)
        xm = jnp.asarray(traj.measured_state[j])
        u = jnp.asarray(traj.control[j])

        def channel(x, v):
            xs = tuple(x[i] for i in range(model.n_states))
            return out.output(xs, nominal), out.m1(xs, nominal), out.m2(xs, v, nominal)

        y, m1, m2 = jax.vmap(channel)(xm, u)
        est = estimators.get(kind)
        alone, _ = est.run(loop.params.estimators[kind], y, m1, m2, loop.params.sample_time)
        scale = np.max(np.abs(traj.friction[j]))
        np.testing.assert_allclose(traj.estimate[j], np.asarray(alone), atol=1e-9 * scale)


@pytest.mark.slow
def test_nlga_loop_is_untouched_by_the_rivals():
    """Compiling the rivals in does not change the NLGA (or model) loop: same metrics, bit for
    bit, with and without them; a scenario with compensator.kind = nlga compiles none in."""
    s = short("cart_pole")
    loop = jaxftc.build(s)
    assert loop.config.estimators == ()
    key = jax.random.key(1)
    alone = jax.jit(rollout_metrics)(loop, key)
    both = jax.jit(rollout_metrics)(loop.with_estimators(RIVALS), key)
    for a, b in zip(alone, both, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    assert jaxftc.build(s.with_overrides({"compensator.kind": "dob"})).config.estimators == (
        estimators.get("dob"),
    )


def _output_gradient(plant, nominal, x0, h=1e-6):
    """dy/dx at x0 by central differences in NumPy (independent of jax.grad)."""
    g = np.zeros(plant.n_states)
    for j in range(plant.n_states):
        xp, xm_ = np.array(x0, float), np.array(x0, float)
        xp[j] += h
        xm_[j] -= h
        yp = float(plant.decoupled_output(tuple(jnp.asarray(v) for v in xp), nominal))
        ym = float(plant.decoupled_output(tuple(jnp.asarray(v) for v in xm_), nominal))
        g[j] = (yp - ym) / (2 * h)
    return g


@pytest.mark.parametrize("name", plants.names())
def test_derived_default_gains_follow_their_rules(name):
    """kalman.output_noise = sum (dy/dx_i sigma_i)^2; friction_intensity = w^4 r T / M1^2 (the
    Butterworth rule at w = 12 rad/s); initial variance F^2; super_twisting L = w |M1| F and
    eps = sqrt(r); each to the 4 significant digits they are rounded to."""
    s = jaxftc.default_scenario(name)
    plant = s.plant_model
    nominal = plant.params(s.nominal)
    x0, _ = plant.equilibrium(nominal)
    dy = _output_gradient(plant, nominal, x0)
    m1 = abs(float(decoupled_output(plant).m1(tuple(jnp.asarray(v) for v in x0), nominal)))
    r = float(np.sum((dy * np.asarray(s.noise.state_std)) ** 2))
    force = max(s.friction.coulomb, s.friction.static) + abs(s.friction.offset)
    w, T = 12.0, s.simulation.sample_time
    g = estimator_gains(s)
    rel = 6e-4  # 4 significant digits
    assert g["kalman"]["output_noise"] == pytest.approx(r, rel=rel)
    assert g["kalman"]["friction_intensity"] == pytest.approx(w**4 * r * T / m1**2, rel=2 * rel)
    assert g["kalman"]["initial_friction_variance"] == pytest.approx(force**2, rel=rel)
    assert g["super_twisting"]["derivative_bound"] == pytest.approx(w * m1 * force, rel=rel)
    assert g["super_twisting"]["smoothing"] == pytest.approx(math.sqrt(r), rel=2 * rel)
    assert g["eso"]["observer_bandwidth"] == 18.6 and g["dob"]["q_bandwidth"] == 12.0
    # Given values are kept as they are.
    given = estimator_gains(s.with_overrides({"kalman.output_noise": 2.5}))
    assert given["kalman"]["output_noise"] == 2.5


@pytest.mark.slow
@pytest.mark.parametrize(
    "kind, gain", [("eso", "observer_bandwidth"), ("kalman", "friction_intensity")]
)
def test_gradient_through_the_loop_matches_finite_differences(kind, gain):
    """d(mean square estimate error)/d(gain) through the whole closed loop (smooth friction,
    float64) = central differences of the same function, rtol 1e-5."""
    s = short("two_mass", **{"compensator.kind": kind, "friction.smoothing": 0.011})
    s = s.with_overrides({"simulation.duration": 3.0, "metrics.window_start": 2.0})
    loop = jaxftc.build(s)
    key = jax.random.key(0)

    def loss(log_value):
        gains = loop.params.estimators[kind]._replace(**{gain: jnp.exp(log_value)})
        new = loop.replace(estimators={**loop.params.estimators, kind: gains})
        return rollout_metrics(new, key).compensator_estimate_rmse ** 2

    z = jnp.log(getattr(loop.params.estimators[kind], gain))
    value_and_grad = jax.jit(jax.value_and_grad(loss))  # one program: values and gradient
    g = float(value_and_grad(z)[1])
    h = 1e-4
    fd = (float(value_and_grad(z + h)[0]) - float(value_and_grad(z - h)[0])) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-5)
    assert abs(g) > 0


def test_channel_check_refuses_a_sign_changing_m1():
    """An estimator dividing by M1 is refused, naming it, on a plant whose M1 changes sign; the
    Kalman filter and NLGA, which do not divide by it, are accepted."""
    from test_compare import Crank

    crank = Crank()
    nominal = crank.params({"inertia": 1.0})
    for kind in ("eso", "dob", "super_twisting"):
        with pytest.raises(jaxftc.DesignError, match=f"'{kind}' divides by M1"):
            estimators.check_channel(kind, crank, nominal)
    estimators.check_channel("kalman", crank, nominal)
    s = jaxftc.default_scenario(crank)
    with pytest.raises(jaxftc.DesignError, match="changes sign"):
        jaxftc.build(s.with_overrides({"compensator.kind": "eso"}))
    jaxftc.build(s.with_overrides({"compensator.kind": "kalman"}))


def test_scenario_sections_of_the_estimators():
    """[eso]/[dob]/[kalman]/[super_twisting] are validated like every section, round-trip
    through TOML with their derived gains unset, and the kinds are accepted."""
    s = jaxftc.Scenario()
    with pytest.raises(jaxftc.ScenarioError, match=r"eso\.observer_bandwidth = -1"):
        s.with_overrides({"eso.observer_bandwidth": -1.0})
    with pytest.raises(jaxftc.ScenarioError, match="unknown key 'kalman.gain'"):
        s.with_overrides({"kalman.gain": 1.0})
    s2 = s.with_overrides({"compensator.kind": "super_twisting", "dob.q_bandwidth": 30.0})
    text = s2.to_toml()
    assert "# friction_intensity = ..." in text and "q_bandwidth = 30.0" in text
    back = jaxftc.Scenario.from_dict(__import__("tomllib").loads(text))
    assert back == s2
    assert s2.kalman.friction_intensity is None


@pytest.mark.slow
def test_monte_carlo_compares_the_rivals_with_common_random_numbers():
    """montecarlo.compensators picks the kinds run on every sampled scenario: the nlga column
    of a Monte Carlo of (nlga, eso, kalman) equals the nlga column of the default four-kind
    Monte Carlo (same runs, same noise) to 1e-12; a bad list is refused by name."""
    import montecarlo
    from montecarlo.engine import Engine

    s = short("two_mass", **{"simulation.duration": 2.0, "metrics.window_start": 1.0})
    cfg = montecarlo.from_tables(s, {"runs": 4, "duration": 2.0, "switch_on": 1.0})
    loop = jaxftc.build(cfg.scenario)
    four = Engine(loop, cfg.distribution, 0, 4).run_chunk(0, 4)
    three = Engine(loop, cfg.distribution, 0, 4, compensators=("nlga", "eso", "kalman"))
    got = three.run_chunk(0, 4)
    np.testing.assert_allclose(
        got.metrics["tracking_rmse"][:, 0], four.metrics["tracking_rmse"][:, 1], rtol=1e-12
    )
    assert np.all(got.metrics["tracking_rmse"][:, 1] < four.metrics["tracking_rmse"][:, 0])
    with pytest.raises(jaxftc.ScenarioError, match="'luenberger' is not one of"):
        montecarlo.from_tables(s, {"compensators": ["nlga", "luenberger"]})
    with pytest.raises(jaxftc.ScenarioError, match="appears twice"):
        montecarlo.from_tables(s, {"compensators": ["eso", "eso"]})
