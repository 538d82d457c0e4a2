"""Generic NLGA design of a disturbance-decoupled scalar output (paper Sec. 3, Eq. 10-15).

Given an input-affine system ``dx/dt = n(x) + g(x) u + l(x) f + p_d(x) d`` and a candidate
output ``xbar(x)``, differentiating along the dynamics gives::

    d xbar/dt = M1(x) f + M2(x, u) + L_{p_d} xbar(x) d,
    M1 = L_l xbar,    M2 = L_n xbar + (L_g xbar) u,

where ``L_v xbar = (d xbar/dx) v`` is the Lie derivative. The output is usable by the adaptive
filter when it is decoupled from the disturbance (``L_{p_d} xbar = 0``) and the fault is
detectable in it (``L_l xbar != 0``). :func:`design` derives ``M1`` and ``M2`` by automatic
differentiation (``jax.jvp``) and checks both conditions on sample states.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

VectorField = Callable[[Array, Any], Array]
ScalarMap = Callable[[Array, Any], Array]


class DesignError(ValueError):
    """The candidate output is not decoupled from the disturbance, or the fault is not visible."""


@dataclass(frozen=True)
class InputAffineSystem:
    """Vector fields ``n, g, l, p_d`` of paper Eq. 3, each ``f(x, params) -> (n_x,)``."""

    drift: VectorField
    input_field: VectorField
    fault_field: VectorField
    disturbance_field: VectorField


def lie_derivative(h: ScalarMap, v: VectorField, x: Array, params: Any) -> Array:
    """``L_v h(x) = (dh/dx)(x) v(x)``, by one forward-mode product.

    ``x`` is an ``(n,)`` array or a tuple of ``n`` scalars (the rollout keeps its state as
    scalars, contiguous under ``vmap``); the tangent takes the same structure.
    """
    field = v(x, params)
    tangent = tuple(field[j] for j in range(len(x))) if isinstance(x, tuple) else field
    return jax.jvp(lambda z: h(z, params), (x,), (tangent,))[1]


@dataclass(frozen=True)
class DecoupledOutput:
    """A checked NLGA design: the output ``xbar`` and its ``M1``, ``M2`` (paper Eq. 10, 14, 15)."""

    system: InputAffineSystem
    output: ScalarMap
    closed_form: Callable[[Array, Array, Any], tuple[Array, Array]] | None = None
    """``(x, u, params) -> (M1, M2)`` equal to the Lie derivatives (a plant's
    ``output_rates``), used instead of autodiff when given; :func:`design` checks it."""

    def m1(self, x: Array, params: Any) -> Array:
        """``M1(x) = L_l xbar`` (paper Eq. 14)."""
        if self.closed_form is not None:
            return self.closed_form(x, jnp.zeros_like(x[0]), params)[0]
        return lie_derivative(self.output, self.system.fault_field, x, params)

    def m2(self, x: Array, u: Array, params: Any) -> Array:
        """``M2(x, u) = L_n xbar + (L_g xbar) u`` (paper Eq. 15)."""
        if self.closed_form is not None:
            return self.closed_form(x, u, params)[1]
        return (
            lie_derivative(self.output, self.system.drift, x, params)
            + lie_derivative(self.output, self.system.input_field, x, params) * u
        )

    def autodiff(self) -> DecoupledOutput:
        """This design with ``M1``, ``M2`` derived by autodiff (any closed form dropped)."""
        return dataclasses.replace(self, closed_form=None)

    def disturbance_gain(self, x: Array, params: Any) -> Array:
        """``L_{p_d} xbar``: zero for a decoupled design."""
        return lie_derivative(self.output, self.system.disturbance_field, x, params)


def _conditions(out: DecoupledOutput, check_closed_form: bool) -> Callable:
    """The design's checks as one compiled program of ``(sample_states, params)`` (eagerly,
    every primitive compiles on its own: seconds). The same function object compiles once per
    shape and dtype: :func:`plant_design` keeps one per plant (:func:`_plant_conditions`)."""
    system, output, closed_form = out.system, out.output, out.closed_form
    derived = out.autodiff()

    @jax.jit
    def conditions(xs, params):
        grad = jax.vmap(jax.grad(lambda x: output(x, params)))(xs)
        pd = jax.vmap(lambda x: system.disturbance_field(x, params))(xs)
        lf = jax.vmap(lambda x: system.fault_field(x, params))(xs)
        gain_d = jax.vmap(lambda x: out.disturbance_gain(x, params))(xs)
        gain_f = jax.vmap(lambda x: derived.m1(x, params))(xs)
        norm = jnp.linalg.norm(grad, axis=-1)
        checks = (
            gain_d,
            gain_f,
            norm * jnp.linalg.norm(pd, axis=-1),
            norm * jnp.linalg.norm(lf, axis=-1),
        )
        if closed_form is None or not check_closed_form:
            return checks
        # At u = 1: M2 = L_n xbar + L_g xbar = (dxbar/dx) (n + g).
        field = jax.vmap(lambda x: system.drift(x, params) + system.input_field(x, params))(xs)
        one = jnp.ones(xs.shape[:1], xs.dtype)
        closed = jax.vmap(lambda x, u: jnp.stack(closed_form(x, u, params)))(xs, one)
        m2 = jnp.sum(grad * field, axis=-1)
        return checks + ((closed, m2, norm * jnp.linalg.norm(field, axis=-1)),)

    return conditions


@functools.cache
def _plant_conditions(plant) -> tuple[DecoupledOutput, Callable]:
    """A plant's design and its compiled checks, made once per plant: every build of a loop
    re-traced and re-compiled them before (0.6-0.9 s of a repeated build).

    jaxftc's own plants' closed forms are checked by its tests (tests/test_nlga.py); any other
    plant's, a subclass of one of them too (its fields may differ), at every design."""
    own = type(plant).__module__.startswith(__package__ + ".plants.")
    out = plant_output(plant)
    return out, _conditions(out, check_closed_form=not own)


def design(
    system: InputAffineSystem,
    output: ScalarMap,
    params: Any,
    sample_states: Array,
    rtol: float = 1e-6,
    state_names: tuple[str, ...] | None = None,
    closed_form: Callable[[Array, Array, Any], tuple[Array, Array]] | None = None,
    check_closed_form: bool = True,
) -> DecoupledOutput:
    """Derive ``M1``, ``M2`` for ``output`` and check decoupling and detectability.

    Args:
        system: the input-affine model.
        output: candidate decoupled output ``xbar(x, params) -> ()``.
        params: model parameters (the nominal ones the filter will use).
        sample_states: states to check the conditions on, shape ``(k, n_x)``.
        rtol: a condition holds when ``|L_{p_d} xbar| <= rtol * |dxbar/dx| |p_d|`` (decoupling)
            and ``|L_l xbar| > rtol * |dxbar/dx| |l|`` (detectability) at every sample.
        state_names: names of the state variables, for the error message.
        closed_form: ``(x, u, params) -> (M1, M2)`` to use instead of autodiff (a plant's
            ``output_rates``); checked against the autodiff ``M1``, ``M2`` at every sample
            state with ``u = 1`` (``M1`` does not depend on ``u``), to ``rtol`` times
            ``|dxbar/dx| |l|`` and ``|dxbar/dx| |n + g|``.
        check_closed_form: ``False`` skips that check (it doubles the check's compile time,
            about 0.3 s: :func:`plant_design` skips it for jaxftc's own plants, whose closed
            forms its tests check).

    Returns:
        The design, with ``m1``/``m2`` ready for use inside ``jit``/``vmap``/``grad``.

    Raises:
        DesignError: naming the first sample state where a condition fails.
    """
    out = DecoupledOutput(system, output, closed_form)
    conditions = _conditions(out, check_closed_form)
    return _check(out, conditions, params, sample_states, rtol, state_names)


def _check(out, conditions, params, sample_states, rtol, state_names) -> DecoupledOutput:
    """Run the compiled ``conditions`` (:func:`_conditions`) and raise on the first failure."""
    xs = jnp.asarray(sample_states)
    gain_d, gain_f, scale_d, scale_f, *rates = jax.tree.map(np.asarray, conditions(xs, params))
    names = state_names or tuple(f"x{j + 1}" for j in range(xs.shape[-1]))

    def where(i):
        values = np.asarray(xs[i]).tolist()
        return "state " + ", ".join(f"{n} = {v:.4g}" for n, v in zip(names, values, strict=True))

    bad = np.flatnonzero(~(np.abs(gain_d) <= rtol * scale_d + 1e-300))
    if bad.size:
        i = int(bad[0])
        raise DesignError(
            f"output is not decoupled from the disturbance: L_pd xbar = {gain_d[i]:.3g} "
            f"at {where(i)} (allowed: |L_pd xbar| <= {rtol:g} x scale)"
        )
    bad = np.flatnonzero(~(np.abs(gain_f) > rtol * scale_f))
    if bad.size:
        i = int(bad[0])
        raise DesignError(
            f"fault is not detectable in the output: L_l xbar = {gain_f[i]:.3g} "
            f"at {where(i)} (needs L_l xbar != 0)"
        )
    for closed, m2, scale_m2 in rates:
        for name, value, exact, scale in (
            ("M1", closed[:, 0], gain_f, scale_f),
            ("M2", closed[:, 1], m2, scale_m2),
        ):
            bad = np.flatnonzero(~(np.abs(value - exact) <= rtol * scale + 1e-300))
            if bad.size:
                i = int(bad[0])
                raise DesignError(
                    f"output_rates: closed-form {name} = {value[i]:.6g} but the Lie derivative "
                    f"is {exact[i]:.6g} at {where(i)}, u = 1 (allowed: |difference| <= "
                    f"{rtol:g} x scale)"
                )
    return out


def system(plant) -> InputAffineSystem:
    """A :class:`~jaxftc.plants.Plant` as an :class:`InputAffineSystem` (fields as arrays;
    the fault field is the input field: friction enters where the input does)."""
    from .plants.base import stack

    def field(method):
        return lambda x, p: stack(method(x, p))

    return InputAffineSystem(
        field(plant.drift),
        field(plant.input_field),
        field(plant.input_field),
        field(plant.disturbance_field),
    )


def plant_design(plant, params: Any, sample_states: Array | None = None) -> DecoupledOutput:
    """Checked design for a plant with its decoupled output.

    Args:
        plant: a :class:`~jaxftc.plants.Plant`.
        params: its nominal parameters (the model the filter uses).
        sample_states: states to check on; default :meth:`~jaxftc.plants.Plant.sample_states`.

    Raises:
        DesignError: naming the state where decoupling or detectability fails.
    """
    if sample_states is None:
        sample_states = plant.sample_states()
    dtype = jnp.asarray(params[0]).dtype
    out, conditions = _plant_conditions(plant)
    return _check(
        out,
        conditions,
        params,
        jnp.asarray(sample_states, dtype),
        float(jnp.finfo(dtype).eps) * 64,
        plant.state_names,
    )


def plant_output(plant) -> DecoupledOutput:
    """A plant's decoupled output as a :class:`DecoupledOutput`, with its closed-form
    ``output_rates`` if it has them (unchecked: :func:`plant_design` checks it)."""
    return DecoupledOutput(system(plant), plant.decoupled_output, plant.output_rates)
