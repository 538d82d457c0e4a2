"""The closed-loop rollout: jit/vmap/grad composition, gradients against finite differences,
the filter replayed alone, convergence to the continuous-time loop (scipy), dtypes."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxftc
from jaxftc import adaptive_filter as af
from jaxftc import friction
from jaxftc.plants import CartPole
from jaxftc.plants import cart_pole as plant
from jaxftc.rollout import decoupled_output

CART_POLE_OUTPUT = decoupled_output(CartPole())

SHORT = {"simulation.duration": 2.0, "compensator.switch_on": 1.0}

ROLLOUT = jax.jit(jaxftc.rollout)
"""One jitted rollout for the module: a loop of the same shapes reuses its compiled program."""


@pytest.fixture(scope="module")
def short_loop():
    return jaxftc.build(jaxftc.Scenario().with_overrides(SHORT))


@pytest.fixture(scope="module")
def short_run(short_loop):
    return ROLLOUT(short_loop, jax.random.key(3))


def test_trajectory_shapes_and_timing(short_loop, short_run):
    traj, metrics = short_run
    n = short_loop.config.n_steps
    assert traj.state.shape == (n, 4) and traj.control.shape == (n,)
    np.testing.assert_allclose(traj.time, np.arange(n) * 1e-3, atol=1e-12)
    np.testing.assert_array_equal(traj.state[0], [0, 0, 0, 0])
    # compensation only from the switch-on time, and then equal to the NLGA estimate
    on = np.asarray(traj.time) >= 1.0
    np.testing.assert_array_equal(traj.compensation[~on], 0.0)
    np.testing.assert_array_equal(traj.compensation[on], traj.friction_estimate[on])
    # metrics are what the trajectory says, over the stated windows
    err = np.asarray(traj.state[:, 0] - traj.reference)
    np.testing.assert_allclose(metrics.tracking_rmse, np.sqrt(np.mean(err[on] ** 2)), rtol=1e-10)
    np.testing.assert_allclose(
        metrics.tracking_rmse_before, np.sqrt(np.mean(err[~on] ** 2)), rtol=1e-10
    )
    fe = np.asarray(traj.friction_estimate - traj.friction)
    np.testing.assert_allclose(
        metrics.friction_estimate_rmse, np.sqrt(np.mean(fe[on] ** 2)), rtol=1e-10
    )
    np.testing.assert_allclose(
        metrics.max_abs_excursion, np.max(np.abs(traj.state[on, 2])), rtol=1e-12
    )
    np.testing.assert_allclose(
        metrics.control_effort, np.sqrt(np.mean(np.asarray(traj.control)[on] ** 2)), rtol=1e-10
    )


def test_noise_and_disturbance_have_the_configured_statistics(short_run):
    traj, _ = short_run
    noise = np.asarray(traj.measured_state - traj.state)
    np.testing.assert_allclose(noise.std(axis=0), [1e-4, 1e-2, 1e-3, 1e-2], rtol=0.05)
    assert np.asarray(traj.disturbance).std() == pytest.approx(5e-3, rel=0.05)


def test_filter_replayed_alone_reproduces_the_in_loop_estimates(short_loop, short_run):
    traj, _ = short_run
    p = short_loop.params
    xm, u = traj.measured_state, traj.control
    y = jax.vmap(plant.horizontal_momentum_velocity, (0, None))(xm, p.nominal)
    m1 = jax.vmap(CART_POLE_OUTPUT.m1, (0, None))(xm, p.nominal)
    m2 = jax.vmap(CART_POLE_OUTPUT.m2, (0, 0, None))(xm, u, p.nominal)
    estimates, _ = jax.jit(af.run)(p.filter, y, m1, m2, p.sample_time)
    # the same arithmetic; XLA may fuse it differently inside the loop (FMA): <= 2 ulp apart
    np.testing.assert_array_max_ulp(np.asarray(estimates), np.asarray(traj.friction_estimate), 2)


def test_vmap_over_keys_equals_single_runs(short_loop):
    keys = jax.random.split(jax.random.key(0), 3)
    batched = jax.jit(jax.vmap(jaxftc.rollout_metrics, (None, 0)))(short_loop, keys)
    for i in range(3):  # against single runs of short_run's program
        np.testing.assert_allclose(
            batched.tracking_rmse[i], ROLLOUT(short_loop, keys[i])[1].tracking_rmse, rtol=1e-12
        )


def test_vmap_over_a_parameter_and_over_compensators(short_loop):
    key = jax.random.key(1)

    def run(beta):
        f = short_loop.params.filter._replace(forgetting_factor=beta)
        return jaxftc.rollout_metrics(short_loop.replace(filter=f), key).friction_estimate_rmse

    betas = jnp.array([3.0, 12.0, 40.0])
    batched = jax.jit(jax.vmap(run))(betas)
    for b, value in zip(betas, batched, strict=True):  # against short_run's program
        f = short_loop.params.filter._replace(forgetting_factor=b)
        one = ROLLOUT(short_loop.replace(filter=f), key)[1].friction_estimate_rmse
        np.testing.assert_allclose(value, one, rtol=1e-12)

    selectors = jnp.stack(
        [short_loop.with_compensator(k).params.compensator for k in ("none", "nlga", "oracle")]
    )
    by_comp = jax.jit(
        jax.vmap(lambda s: jaxftc.rollout_metrics(short_loop.replace(compensator=s), key))
    )(selectors)
    # the uncompensated half is common to all: the same noise, the same plant until switch-on
    np.testing.assert_allclose(
        by_comp.tracking_rmse_before, by_comp.tracking_rmse_before[0], rtol=1e-12
    )
    assert len(set(np.round(np.asarray(by_comp.tracking_rmse), 12))) == 3


@pytest.mark.parametrize("stream", ["per_step", "counter"])
def test_compensators_batched_together_share_one_noise_draw(short_loop, stream):
    """Under a vmap over compensators the scan carries every state batched but the noise: the
    draw (and per_step's next sample key) stays one per run, computed once for all of them."""
    loop = short_loop.with_config(noise_stream=stream)
    selectors = jnp.stack(
        [loop.with_compensator(k).params.compensator for k in ("none", "nlga", "oracle")]
    )

    def f(s):
        return jaxftc.rollout_metrics(loop.replace(compensator=s), jax.random.key(1))

    def scans(jaxpr):
        for e in jaxpr.eqns:
            if e.primitive.name == "scan":
                yield e
            for sub in jax.extend.core.jaxprs_in_params(e.params):
                yield from scans(sub)

    (scan,) = scans(jax.make_jaxpr(jax.vmap(f))(selectors).jaxpr)
    start = scan.params["num_consts"]
    carries = [v.aval for v in scan.invars[start : start + scan.params["num_carry"]]]
    n = loop.config.plant.n_states
    noise = n + 1 if stream == "counter" else n + 1 + 2  # the draw (+ the key's two words)
    unbatched = [a for a in carries if a.shape[:1] != (3,)]
    assert len(unbatched) == noise, unbatched
    assert all(a.shape == () for a in unbatched)
    assert len(carries) - noise > 20  # states, filter, metrics: batched over the three


class _AutodiffCartPole(CartPole):
    output_rates = None  # M1, M2 by autodiff of the decoupled output, as for any plant


def test_the_closed_form_rates_change_no_number(short_loop):
    """The cart-pole's closed-form ``M1 = 1/(M+m)``, ``M2 = u/(M+m)`` in the rollout give the
    trajectory and metrics of the generic autodiff Lie derivatives, up to float64 rounding."""
    key = jax.random.key(6)
    closed = ROLLOUT(short_loop, key)
    derived = ROLLOUT(short_loop.with_config(plant=_AutodiffCartPole()), key)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12), closed, derived
    )
    assert float(jnp.max(jnp.abs(closed[0].friction_estimate))) > 0.1  # the filter ran


@pytest.mark.slow
@pytest.mark.parametrize("smoothing", [0.0, 1e-3])
def test_static_smoothing_choice_changes_no_number(smoothing):
    """build fixes sign/tanh statically (``smooth_friction``); deciding by the traced
    smoothing leaves instead (``None``) gives the same trajectory and metrics up to float64
    rounding (the two programs fuse differently), with the LuGre model too (whose bristle rate
    has the sign), and the flag follows the scenario."""
    for model, substeps in (("stribeck", 1), ("lugre", 8)):
        s = jaxftc.Scenario().with_overrides(
            {
                **SHORT,
                "friction.smoothing": smoothing,
                "friction.model": model,
                "simulation.substeps": substeps,
            }
        )
        loop = jaxftc.build(s)
        assert loop.config.smooth_friction is (smoothing > 0)
        key = jax.random.key(5)
        static = ROLLOUT(loop, key)
        traced = ROLLOUT(loop.with_config(smooth_friction=None), key)
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12), static, traced
        )


def smooth_loss_setup():
    s = jaxftc.Scenario().with_overrides(
        {**SHORT, "friction.smoothing": 1e-3, "simulation.duration": 1.5}
    )
    loop = jaxftc.build(s)
    keys = jax.random.split(jax.random.key(7), 2)

    def loss(log_gains):
        beta, lam = jnp.exp(log_gains)
        f = loop.params.filter._replace(forgetting_factor=beta, bandwidth=lam)
        m = jax.vmap(jaxftc.rollout_metrics, (None, 0))(loop.replace(filter=f), keys)
        return jnp.mean(m.friction_estimate_rmse**2 + 10.0 * m.tracking_rmse**2)

    return loss


def test_gradient_in_beta_lambda_equals_central_differences():
    loss = smooth_loss_setup()
    x0 = jnp.log(jnp.array([12.0, 8.8]))
    # One program for both: the gradient at x0 and the loss's values at x0 +- h (its forward
    # half), so the differences are of the very function that was differentiated.
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    grad = np.asarray(value_and_grad(x0)[1])
    h = 1e-5
    up_down = [(value_and_grad(x0 + h * e)[0], value_and_grad(x0 - h * e)[0]) for e in np.eye(2)]
    fd = np.array([(up - down) / (2 * h) for up, down in up_down])
    np.testing.assert_allclose(grad, fd, rtol=1e-4)
    assert np.all(np.abs(grad) > 0)


@pytest.mark.slow
def test_gradient_with_respect_to_physical_parameters_and_remat():
    s = jaxftc.Scenario().with_overrides({**SHORT, "friction.smoothing": 1e-3})
    loop = jaxftc.build(s)
    key = jax.random.key(2)

    def loss(coulomb, remat):
        fr = loop.params.friction._replace(coulomb=coulomb)
        return jaxftc.rollout_metrics(loop.replace(friction=fr), key, remat=remat).tracking_rmse

    g = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    (_, g_plain), (_, g_remat) = g(0.25, False), g(0.25, True)
    np.testing.assert_allclose(g_plain, g_remat, rtol=1e-10)
    h = 1e-5  # the values at 0.25 +- h from the same program (its forward half)
    np.testing.assert_allclose(
        g_plain, (g(0.25 + h, False)[0] - g(0.25 - h, False)[0]) / (2 * h), rtol=1e-4
    )


def _continuous_loop(loop, t_end):
    """The same loop in continuous time (controller and filter analog), by scipy."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), loop.params)
    nominal_mass = float(p.nominal.cart_mass + p.nominal.pole_mass)
    beta, lam = float(p.filter.forgetting_factor), float(p.filter.bandwidth)
    K = np.asarray(p.gain)
    fx = jax.jit(lambda x, u, F: plant.vector_field(x, u, F, 0.0, loop.params.plant))
    fric = jax.jit(lambda v: friction.stribeck(v, loop.params.friction))
    xbar = jax.jit(lambda x: plant.horizontal_momentum_velocity(x, loop.params.nominal))

    def rhs(t, s):
        x, (m1f, m2f, yf, P, fhat) = s[:4], s[4:]
        r = float(p.reference.amplitude) * t / float(p.reference.period)
        u = -K @ (x - np.array([r, 0, 0, 0])) - fhat
        y = float(xbar(x))
        m1, m2 = 1.0 / nominal_mass, u / nominal_mass  # docs/model.md's closed forms
        n2 = 1 + m1f**2
        eps = (y - m1f * fhat - m2f - lam * yf) / n2
        dx = np.asarray(fx(x, u, fric(x[1])))
        return np.concatenate(
            [
                dx,
                [
                    -lam * m1f + m1,
                    -lam * m2f + m2,
                    -lam * yf + y,
                    beta * P - P**2 * m1f**2 / n2,
                    P * eps * m1f,
                ],
            ]
        )

    s0 = np.concatenate([p.initial_state, [0, 0, 0, float(p.filter.initial_covariance), 0]])
    return solve_ivp(rhs, (0, t_end), s0, method="LSODA", rtol=1e-10, atol=1e-12, dense_output=True)


@pytest.mark.slow
def test_sampled_loop_converges_to_the_continuous_time_loop():
    t_end = 3.0  # inside the first sawtooth period: a smooth reference
    base = {
        "simulation.duration": t_end,
        "compensator.switch_on": 0.0,
        "noise.state_std": [0.0] * 4,
        "disturbance.std": 0.0,
        "friction.smoothing": 1e-2,
        "metrics.window_start": 0.0,
    }
    sol = None
    errors = []
    for ts in (4e-3, 2e-3, 1e-3, 5e-4):
        loop = jaxftc.build(
            jaxftc.Scenario().with_overrides({**base, "simulation.sample_time": ts})
        )
        if sol is None:
            sol = _continuous_loop(loop, t_end)
            assert sol.success
        traj, _ = ROLLOUT(loop, jax.random.key(0))
        ref = sol.sol(np.asarray(traj.time))
        err_x = np.max(np.abs(np.asarray(traj.state) - ref[:4].T) / np.array([0.1, 0.1, 0.01, 0.1]))
        err_f = np.max(np.abs(np.asarray(traj.friction_estimate) + ref[8]))
        errors.append(max(err_x, err_f))
    errors = np.array(errors)
    ratios = errors[:-1] / errors[1:]
    assert np.all(ratios > 1.6), (errors, ratios)  # first order in the sample time
    assert errors[-1] < 2e-2, errors


@pytest.mark.slow
def test_float32_and_float64_agree():
    s = jaxftc.Scenario().with_overrides(SHORT)
    m64 = jax.jit(jaxftc.rollout_metrics)(jaxftc.build(s, jnp.float64), jax.random.key(5))
    loop32 = jaxftc.build(s, jnp.float32)
    assert loop32.params.gain.dtype == jnp.float32
    m32 = jax.jit(jaxftc.rollout_metrics)(loop32, jax.random.key(5))
    assert m32.tracking_rmse.dtype == jnp.float32
    for name in ("tracking_rmse", "friction_estimate_rmse", "max_abs_excursion", "control_effort"):
        np.testing.assert_allclose(getattr(m32, name), getattr(m64, name), rtol=2e-3)


def test_diverging_run_is_frozen_and_flagged():
    s = jaxftc.Scenario().with_overrides(
        {
            **SHORT,
            "simulation.state_limit": [float("inf"), float("inf"), 0.05, float("inf")],
            "initial.state": [0, 0, 0.1, 0],
        }
    )
    traj, m = ROLLOUT(jaxftc.build(s), jax.random.key(0))
    assert bool(m.diverged) and not bool(m.nonfinite)
    np.testing.assert_array_equal(traj.state[-1], traj.state[-2])


@pytest.mark.slow
@pytest.mark.parametrize("stream", ["counter", "per_step", "block"])
def test_the_kept_estimate_error_is_the_decimated_trajectory(short_loop, stream):
    """rollout_estimate_error (samples kept in the scan's carry, one written per step) against
    rollout(every=E) (the whole trajectory, nested scans): same sample times bit for bit, the
    same errors and metrics to 1e-12 (float64), for every noise stream (block: the sample
    index is an extra scan input)."""
    from jaxftc.rollout import rollout_estimate_error

    loop = short_loop.with_config(noise_stream=stream).with_compensator("nlga")
    n = loop.config.n_steps
    every = next(e for e in (40, 25, 20, 10, 5, 4, 2) if n % e == 0 and n // e >= 10)
    key = jax.random.key(7)
    (time, error), m = jax.jit(rollout_estimate_error, static_argnums=2)(loop, key, every)
    traj, m_ref = jax.jit(jaxftc.rollout, static_argnames="every")(loop, key, every=every)
    assert time.shape == error.shape == (n // every,)
    np.testing.assert_array_equal(np.asarray(time), np.asarray(traj.time))
    ref = np.asarray(traj.estimate - traj.friction)
    assert np.max(np.abs(ref)) > 1e-3  # the error is not trivially zero
    np.testing.assert_allclose(np.asarray(error), ref, rtol=1e-12, atol=1e-12)
    for a, b in zip(jax.tree.leaves(m), jax.tree.leaves(m_ref), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)
    assert n % 3
    with pytest.raises(ValueError, match="keep_every = 3: must be a positive divisor"):
        rollout_estimate_error(loop, key, 3)
