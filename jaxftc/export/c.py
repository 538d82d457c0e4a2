"""C99 code of an estimator and of a plant's channel, generated from their JAX definitions.

Each function is traced with :func:`jax.make_jaxpr` on scalar inputs of the target dtype and
translated primitive by primitive (:mod:`jaxftc.export.jaxpr_c`): the estimator's
:meth:`~jaxftc.estimators.Estimator.init_state`, :meth:`~jaxftc.estimators.Estimator.estimate`
and :meth:`~jaxftc.estimators.Estimator.update`, and the plant's decoupled output ``y``, ``M1``
and ``M2`` (:func:`jaxftc.nlga.plant_output`). The coefficients
(:meth:`~jaxftc.estimators.Estimator.coefficients`) are computed once in float64 from the
loop's gains and sample time and become the fields of a ``const`` parameter struct.
"""

from __future__ import annotations

import dataclasses
import keyword

import jax
import jax.numpy as jnp
import numpy as np

from .. import estimators
from ..estimators import Sample
from ..nlga import plant_output
from ..rollout import estimator_params
from .jaxpr_c import Expr, Program, real_literal, translate

DTYPES = ("float64", "float32")
"""The C floating types the code is generated in (``double``, ``float``)."""

_C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while".split()
)


def _real(dtype: str) -> str:
    if dtype not in DTYPES:
        raise ValueError(f"dtype {dtype!r}: not one of {', '.join(DTYPES)}")
    return "double" if dtype == "float64" else "float"


def _identifier(parts: list[str], taken: set[str]) -> str:
    name = "_".join(p for p in parts if p) or "value"
    name = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in name)
    if name[0].isdigit() or name in _C_KEYWORDS or keyword.iskeyword(name):
        name = "v_" + name
    base, i = name, 2
    while name in taken:
        name, i = f"{base}_{i}", i + 1
    taken.add(name)
    return name


def _leaf_names(tree, taken: set[str], fallback: str) -> list[str]:
    """C names of a pytree's leaves: its NamedTuple field names (a bare tuple's entries are
    ``fallback_<index>``)."""
    names = []
    for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]:
        parts = []
        for key in path:
            if isinstance(key, jax.tree_util.GetAttrKey):
                parts = [key.name]  # the innermost named field names the leaf
            elif isinstance(key, jax.tree_util.DictKey):
                parts.append(str(key.key))
            elif isinstance(key, jax.tree_util.SequenceKey) and not parts:
                parts = [f"{fallback}_{key.idx}"]
        names.append(_identifier(parts or [fallback], taken))
    return names


def _scalars(tree, what: str) -> list[float]:
    leaves = jax.tree_util.tree_leaves(tree)
    out = []
    for leaf in leaves:
        a = np.asarray(leaf, np.float64)
        if a.shape != ():
            raise ValueError(f"{what}: a leaf of shape {a.shape}; the C export needs scalars")
        out.append(float(a))
    return out


def _float64(tree):
    if not jax.config.jax_enable_x64:
        raise ValueError(
            "the export computes the coefficients in float64: enable it first "
            "(jax.config.update('jax_enable_x64', True))"
        )
    return jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), tree)


@dataclasses.dataclass(frozen=True)
class EstimatorModel:
    """What the C code of one estimator is generated from (float64 values, traced functions)."""

    estimator: estimators.Estimator
    plant: object
    gains: tuple  # the estimator's Params, float64
    coefficients: object  # its coefficients, float64 pytree
    state0: object  # init_state, float64 pytree
    sample_time: float

    @classmethod
    def from_loop(cls, loop, kind: str) -> EstimatorModel:
        estimator = estimators.get(kind).specialise(loop.config)
        gains = _float64(estimator_params(loop, estimator))
        sample_time = jnp.asarray(float(loop.params.sample_time), jnp.float64)
        coefficients = estimator.coefficients(gains, sample_time)
        state0 = estimator.init_state(gains, coefficients, jnp.float64)
        return cls(estimator, loop.config.plant, gains, coefficients, state0, float(sample_time))


@dataclasses.dataclass(frozen=True)
class CEstimator:
    """The generated C of one estimator."""

    files: dict  # file name -> text: the header and the source
    estimate_reads: tuple  # indices of the measured states the estimate reads (in order)


def estimator_files(model: EstimatorModel, dtype: str = "float64") -> CEstimator:
    """The header and source of ``model``'s estimator in C99.

    Args:
        model: from :meth:`EstimatorModel.from_loop`.
        dtype: ``"float64"`` (``double``) or ``"float32"`` (``float``).

    Returns:
        The files ``jaxftc_<kind>.h`` and ``jaxftc_<kind>.c`` and what the estimate reads.

    Raises:
        UnsupportedPrimitive: the estimator's code uses a primitive with no C translation.
        ValueError: the estimator reads the true friction (it cannot be built).
    """
    real = _real(dtype)
    jdtype = jnp.float32 if dtype == "float32" else jnp.float64
    e, plant = model.estimator, model.plant
    kind = e.name
    prefix = f"jaxftc_{kind}"

    taken: set[str] = set()
    coeff_leaves, coeff_tree = jax.tree_util.tree_flatten(model.coefficients)
    coeff_names = _leaf_names(model.coefficients, taken, "coefficient")
    coeff_values = _scalars(model.coefficients, f"{kind} coefficients")
    gain_leaves, gain_tree = jax.tree_util.tree_flatten(model.gains)
    gain_names = [_identifier(["gain", n], taken) for n in model.gains._fields]
    gain_values = _scalars(model.gains, f"{kind} gains")
    state_leaves, state_tree = jax.tree_util.tree_flatten(model.state0)
    state_names = _leaf_names(model.state0, set(), "state")
    _scalars(model.state0, f"{kind} state")

    def scalar():
        return jax.ShapeDtypeStruct((), jdtype)

    nc, ng, ns = len(coeff_leaves), len(gain_leaves), len(state_leaves)
    nx = plant.n_states
    state_args = [Expr(f"s->{n}", "real", frozenset({"s"})) for n in state_names]
    coeff_args = [Expr(f"p->{n}", "real", frozenset({"p"})) for n in coeff_names]
    gain_args = [Expr(f"p->{n}", "real", frozenset({"p"})) for n in gain_names]

    # init(gains, coefficients) -> state
    def init_flat(*flat):
        g = jax.tree_util.tree_unflatten(gain_tree, flat[:ng])
        c = jax.tree_util.tree_unflatten(coeff_tree, flat[ng:])
        return jax.tree_util.tree_leaves(e.init_state(g, c, jdtype))

    init_jaxpr = jax.make_jaxpr(init_flat)(*[scalar() for _ in range(ng + nc)])
    init_prog = Program(real)
    init_out = translate(init_prog, init_jaxpr, [*gain_args, *coeff_args])

    # estimate(state, sample, coefficients) -> (F_hat, state)
    def estimate_flat(*flat):
        s = jax.tree_util.tree_unflatten(state_tree, flat[:ns])
        xm = tuple(flat[ns : ns + nx])
        sample = Sample(xm, flat[ns + nx])
        c = jax.tree_util.tree_unflatten(coeff_tree, flat[ns + nx + 1 :])
        f, s = e.estimate(s, sample, c)
        return [f, *jax.tree_util.tree_leaves(s)]

    measured = [
        _identifier([n], set(state_names) | {"s", "p", "y", "m1", "m2"}) for n in plant.state_names
    ]
    est_jaxpr = jax.make_jaxpr(estimate_flat)(*[scalar() for _ in range(ns + nx + 1 + nc)])
    est_prog = Program(real)
    x_args = [Expr(n, "real", frozenset({n})) for n in measured]
    friction_arg = Expr("true_friction", "real", frozenset({"true_friction"}))
    est_out = translate(est_prog, est_jaxpr, [*state_args, *x_args, friction_arg, *coeff_args])

    # update(state, y, M1, M2, coefficients) -> state
    def update_flat(*flat):
        s = jax.tree_util.tree_unflatten(state_tree, flat[:ns])
        y, m1, m2 = flat[ns : ns + 3]
        c = jax.tree_util.tree_unflatten(coeff_tree, flat[ns + 3 :])
        return jax.tree_util.tree_leaves(e.update(s, y, m1, m2, c))

    upd_jaxpr = jax.make_jaxpr(update_flat)(*[scalar() for _ in range(ns + 3 + nc)])
    upd_prog = Program(real)
    channel_args = [Expr(n, "real", frozenset({n})) for n in ("y", "m1", "m2")]
    upd_out = translate(upd_prog, upd_jaxpr, [*state_args, *channel_args, *coeff_args])

    # The gains are in the struct only where init reads them (the rest are in the
    # coefficients already).
    init_refs = {a.text[3:] for a in gain_args if _reads(init_prog, init_out, a.text)}
    est_live = _live(est_prog, est_out)
    if "true_friction" in est_live:
        raise ValueError(f"estimator {kind!r} reads the true friction: no controller can run it")
    used_measured = [n for n in measured if n in est_live]

    # --- header
    extra = "".join(", " + n for n in used_measured)
    lines = [
        f"/* {prefix}.h: jaxftc's estimator {kind!r},",
        f"   {e.doc or type(e).__name__},",
        f"   generated by `jaxftc export` from jaxftc's own {type(e).__name__} for the plant",
        f"   {plant.name!r} at the sample time T = {model.sample_time!r} s, in {real}.",
        "   Do not edit: regenerate.",
        "",
        "   Per sample k, in this order (the estimate used at k is read before k's update):",
        f"     F_hat = {prefix}_estimate(&state, &params{extra});",
        f"     u_k = u_feedback + F_hat;  (F_hat in {plant.input_unit}, added to the input)",
        f"     {prefix}_update(&state, &params, y_k, M1_k, M2_k);  (M2_k with u_k applied)",
        "   No allocation, no global state; only <math.h>. */",
        f"#ifndef {prefix.upper()}_H",
        f"#define {prefix.upper()}_H",
        "",
        "#include <math.h> /* HUGE_VAL, NAN in the parameters */",
        "",
        "typedef struct {",
    ]
    for n in state_names:
        lines.append(f"    {real} {n};")
    lines += [
        f"}} {prefix}_state;",
        "",
        "/* Constants of the discretisation at T (computed"
        " in float64 by jaxftc) and the gains init reads. */",
        "typedef struct {",
    ]
    for n, v in zip(coeff_names, coeff_values, strict=True):
        lines.append(f"    {real} {n}; /* {v!r} */")
    for n, v in zip(gain_names, gain_values, strict=True):
        if n in init_refs:
            lines.append(f"    {real} {n}; /* {v!r} */")
    lines.append(f"}} {prefix}_params;")
    lines.append("")
    lines.append(
        f"/* The scenario's values: static const {prefix}_params P = {prefix.upper()}_PARAMS; */"
    )
    values = [
        *coeff_values,
        *(v for n, v in zip(gain_names, gain_values, strict=True) if n in init_refs),
    ]
    init_values = ", ".join(real_literal(v, real) for v in values)
    lines.append(f"#define {prefix.upper()}_PARAMS {{ {init_values} }}")
    lines.append("")
    est_signature = (
        f"{real} {prefix}_estimate({prefix}_state *s, const {prefix}_params *p"
        + "".join(f", {real} {n}" for n in used_measured)
        + ")"
    )
    init_signature = f"void {prefix}_init({prefix}_state *s, const {prefix}_params *p)"
    upd_signature = (
        f"void {prefix}_update({prefix}_state *s, const {prefix}_params *p, "
        f"{real} y, {real} m1, {real} m2)"
    )
    lines += [
        "/* The state before the first sample. */",
        init_signature + ";",
        "/* F_hat, N: the friction force estimate applied at this sample"
        + (f"; reads the measured {', '.join(used_measured)}" if used_measured else "")
        + ". */",
        est_signature + ";",
        "/* The state at the next sample from this sample's y, M1, M2 (M2 with u_k). */",
        upd_signature + ";",
        "",
        f"#endif /* {prefix.upper()}_H */",
        "",
    ]
    header = "\n".join(lines)

    # --- source
    src = [
        f"/* {prefix}.c: generated by `jaxftc export` (see {prefix}.h). Do not edit. */",
        f'#include "{prefix}.h"',
        "",
        "#include <math.h>",
        "",
    ]
    src += [init_signature, "{"]
    src += _assign_state(init_prog, init_out, state_names, ("p",))
    src += ["}", "", est_signature, "{"]
    src += _assign_state(
        est_prog,
        est_out[1:],
        state_names,
        ("p", *used_measured),
        result=est_out[0],
    )
    src += ["}", "", upd_signature, "{"]
    src += _assign_state(upd_prog, upd_out, state_names, ("p", "y", "m1", "m2"))
    src += ["}", ""]
    reads = tuple(measured.index(n) for n in used_measured)
    return CEstimator({f"{prefix}.h": header, f"{prefix}.c": "\n".join(src)}, reads)


def _reads(program: Program, outputs, text: str) -> bool:
    """Whether ``outputs`` read the input written ``text`` (directly or through a local)."""
    live = _live(program, outputs)
    if any(o.text == text for o in outputs):
        return True
    return any(name in live and text in expr for name, _, expr, _ in program.statements)


def _live(program: Program, outputs) -> set[str]:
    live: set[str] = set()
    for o in outputs:
        live |= o.deps
    for name, _, _, deps in reversed(program.statements):
        if name in live:
            live |= deps
    return live


def _assign_state(program, outputs, state_names, voidable, result=None) -> list[str]:
    """A function body: the locals, then the state's new fields (those that change), then
    ``return result``; ``(void)`` for each of ``voidable`` that nothing reads (C compilers warn
    of unused parameters)."""
    writes = []
    temps = []
    for name, out in zip(state_names, outputs, strict=True):
        if out.text == f"s->{name}":
            continue
        if out.text.startswith("s->"):  # another field: copy it before any write
            temps.append(f"    const {program.real} n_{name} = {out.text};")
            writes.append(f"    s->{name} = n_{name};")
        else:
            writes.append(f"    s->{name} = {out.text};")
    kept = [o for o, n in zip(outputs, state_names, strict=True) if o.text != f"s->{n}"]
    if result is not None:
        kept.append(result)
    body = program.body(kept)
    live = _live(program, kept)
    unused = [v for v in voidable if v not in live]
    if not writes and "s" not in live:
        unused.insert(0, "s")
    lines = [f"    (void){v};" for v in unused]
    lines += body + temps + writes
    if result is not None:
        lines.append(f"    return {result.text};")
    return lines


def channel_files(plant, nominal, dtype: str = "float64") -> dict[str, str]:
    """The plant's decoupled channel in C99: ``y``, ``M1``, ``M2`` from the measured state and
    the input, in closed form (:func:`jaxftc.nlga.plant_output`), with the nominal model's
    parameters in a ``const`` struct.

    Args:
        plant: the plant (:class:`~jaxftc.plants.Plant`).
        nominal: its nominal parameters (a ``Plant.Params`` of scalars), the model the
            controller uses.
        dtype: ``"float64"`` or ``"float32"``.

    Returns:
        ``{"jaxftc_<plant>_channel.h": text, "jaxftc_<plant>_channel.c": text}``.
    """
    real = _real(dtype)
    jdtype = jnp.float32 if dtype == "float32" else jnp.float64
    out = plant_output(plant)
    prefix = f"jaxftc_{plant.name}"
    fields = list(type(nominal)._fields)
    values = _scalars(nominal, f"{plant.name} parameters")
    names = _leaf_names(nominal, set(), "parameter")
    nx = plant.n_states
    param_args = [Expr(f"p->{n}", "real", frozenset({"p"})) for n in names]
    x_args = [Expr(f"x[{j}]", "real", frozenset({"x"})) for j in range(nx)]
    u_arg = Expr("u", "real", frozenset({"u"}))

    def scalar():
        return jax.ShapeDtypeStruct((), jdtype)

    def flat(fn, with_u):
        def f(*a):
            x = tuple(a[:nx])
            rest = a[nx + 1 :] if with_u else a[nx:]
            p = type(nominal)(*rest)
            return fn(x, a[nx], p) if with_u else fn(x, p)

        return f

    functions = (
        ("output", out.output, False, "y, the decoupled output (the channel's dy/dt = M1 f + M2)"),
        ("m1", out.m1, False, "M1, the fault's gain in dy/dt"),
        ("m2", out.m2, True, "M2, the known part of dy/dt with the input u applied"),
    )
    header = [
        f"/* {prefix}_channel.h: the decoupled channel of the plant {plant.name!r},",
        "   dy/dt = M1 f + M2, from the measured state x and the input u; x in the order",
        *(f"     x[{j}] = {n}" for j, n in enumerate(plant.state_names)),
        "   Generated by `jaxftc export` from jaxftc's NLGA design of the nominal model.",
        "   Do not edit: regenerate. Only <math.h>. */",
        f"#ifndef {prefix.upper()}_CHANNEL_H",
        f"#define {prefix.upper()}_CHANNEL_H",
        "",
        "#include <math.h> /* HUGE_VAL, NAN in the parameters */",
        "",
        "typedef struct {",
        *(
            f"    {real} {n}; /* {f} = {v!r} */"
            for n, f, v in zip(names, fields, values, strict=True)
        ),
        f"}} {prefix}_model;",
        "",
        f"/* The scenario's nominal model: static const {prefix}_model M = "
        f"{prefix.upper()}_MODEL; */",
        f"#define {prefix.upper()}_MODEL {{ {', '.join(real_literal(v, real) for v in values)} }}",
        "",
    ]
    source = [
        f"/* {prefix}_channel.c: generated by `jaxftc export` (see {prefix}_channel.h). */",
        f'#include "{prefix}_channel.h"',
        "",
        "#include <math.h>",
        "",
    ]
    for name, fn, with_u, doc in functions:
        n_in = nx + (1 if with_u else 0) + len(fields)
        jaxpr = jax.make_jaxpr(flat(fn, with_u))(*[scalar() for _ in range(n_in)])
        program = Program(real)
        args = [*x_args, *([u_arg] if with_u else []), *param_args]
        (result,) = translate(program, jaxpr, args)
        signature = (
            f"{real} {prefix}_{name}(const {prefix}_model *p, const {real} x[{nx}]"
            + (f", {real} u" if with_u else "")
            + ")"
        )
        header += [f"/* {doc}. */", signature + ";"]
        live = _live(program, [result])
        voids = [f"    (void){v};" for v in ("p", "x", *(["u"] if with_u else [])) if v not in live]
        source += [
            signature,
            "{",
            *voids,
            *program.body([result]),
            f"    return {result.text};",
            "}",
            "",
        ]
    header += ["", f"#endif /* {prefix.upper()}_CHANNEL_H */", ""]
    return {
        f"{prefix}_channel.h": "\n".join(header),
        f"{prefix}_channel.c": "\n".join(source),
    }


GOLDEN_DURATION = 20.0
"""s: the length of the closed-loop record the golden vectors are taken from."""


@dataclasses.dataclass(frozen=True)
class Golden:
    """One recorded channel of a jaxftc closed-loop run and an estimator's trace on it.

    Every array has shape ``(n_samples,)`` except ``measured_state`` ``(n_samples, n)``.
    """

    time: np.ndarray  # t_k, s
    measured_state: np.ndarray  # x_k + noise, the plant's state units
    control: np.ndarray  # u_k, N (the applied input)
    output: np.ndarray  # y_k
    m1: np.ndarray  # M1_k
    m2: np.ndarray  # M2_k with u_k applied
    estimate: np.ndarray  # the estimator's F_hat at sample k (before k's update), N
    loop_estimate: np.ndarray  # the closed loop's own record of the applied estimator's F_hat

    def columns(self, state_names) -> list[str]:
        return ["t", *state_names, "u", "y", "m1", "m2", "F_hat"]

    def csv(self, state_names) -> str:
        """The record as CSV text, one sample a row, every value as the float64 ``repr``
        (it reads back exactly with ``strtod``)."""
        table = np.column_stack(
            [
                self.time,
                self.measured_state,
                self.control,
                self.output,
                self.m1,
                self.m2,
                self.estimate,
            ]
        )
        rows = [",".join(self.columns(state_names))]
        rows += [",".join(repr(float(v)) for v in row) for row in table]
        return "\n".join(rows) + "\n"


def channel_trace(loop, measured_state, control):
    """``(y, M1, M2)`` of ``loop``'s plant channel (float64 arrays) at recorded measured states
    ``(n_samples, n)`` and inputs ``(n_samples,)``, computed by jaxftc (the nominal model)."""
    plant = loop.config.plant
    out = plant_output(plant)
    nominal = _float64(loop.params.nominal)

    def at(x, u):
        xs = tuple(x[j] for j in range(plant.n_states))
        return out.output(xs, nominal), out.m1(xs, nominal), out.m2(xs, u, nominal)

    xs = jnp.asarray(measured_state, jnp.float64)
    us = jnp.asarray(control, jnp.float64)
    return tuple(np.asarray(a) for a in jax.jit(jax.vmap(at))(xs, us))


def estimator_trace(model: EstimatorModel, measured_state, output, m1, m2) -> np.ndarray:
    """``model``'s estimator run over a recorded channel in the loop's order (``estimate``,
    then ``update``), float64: the estimate at each sample, shape ``(n_samples,)``."""
    e, c = model.estimator, model.coefficients
    zero = jnp.zeros((), jnp.float64)

    def step(s, inputs):
        x, y, a, b = inputs
        f, s = e.estimate(s, Sample(tuple(x[j] for j in range(x.shape[0])), zero), c)
        return e.update(s, y, a, b, c), f

    streams = [jnp.asarray(v, jnp.float64) for v in (measured_state, output, m1, m2)]
    _, f = jax.jit(lambda s0, xs: jax.lax.scan(step, s0, xs))(model.state0, tuple(streams))
    return np.asarray(f)


def golden(loop, kind: str, duration: float = GOLDEN_DURATION, seed: int | None = None) -> Golden:
    """Golden vectors of estimator ``kind``: one closed-loop run of ``loop`` with ``kind``
    compensating (``duration`` s, the scenario's noise), its channel recomputed from the
    record, and the estimator's trace on that channel.

    Args:
        loop: a float64 :class:`~jaxftc.rollout.ClosedLoop` (x64 enabled).
        kind: the estimator.
        duration: s.
        seed: the run's PRNG seed (default 0).
    """
    from ..rollout import rollout

    n = max(1, int(round(duration / float(loop.params.sample_time))))
    run = loop.with_compensator(kind).with_config(n_steps=n)
    key = jax.random.key(0 if seed is None else seed)
    traj, _ = jax.jit(rollout)(run, key)
    xm, u = np.asarray(traj.measured_state, np.float64), np.asarray(traj.control, np.float64)
    y, m1, m2 = channel_trace(run, xm, u)
    model = EstimatorModel.from_loop(run, kind)
    trace = estimator_trace(model, xm, y, m1, m2)
    return Golden(
        np.asarray(traj.time, np.float64),
        xm,
        u,
        y,
        m1,
        m2,
        trace,
        np.asarray(traj.estimate, np.float64),
    )


def test_program(kind: str, plant, estimate_reads=(), dtype: str = "float64") -> str:
    """A C program that reads ``golden.csv`` (the path its first argument, default
    ``golden.csv``), runs the generated estimator on its channel and the channel functions on
    its measured states and inputs, and prints the largest errors, absolute and relative to
    the column's peak, one line each: ``F_hat``, ``y``, ``m1``, ``m2``. ``estimate_reads``:
    :attr:`CEstimator.estimate_reads`."""
    real = _real(dtype)
    prefix, cp = f"jaxftc_{kind}", f"jaxftc_{plant.name}"
    nx = plant.n_states
    return "\n".join(
        [
            f"/* test_{kind}.c: the generated {kind} estimator and {plant.name} channel on the",
            "   golden vectors of jaxftc (generated by `jaxftc export`). Build:",
            f"   cc -std=c99 -O2 test_{kind}.c {prefix}.c {cp}_channel.c -lm -o test_{kind} */",
            "#include <math.h>",
            "#include <stdio.h>",
            "#include <stdlib.h>",
            "#include <string.h>",
            "",
            f'#include "{prefix}.h"',
            f'#include "{cp}_channel.h"',
            "",
            f"#define NX {nx}",
            "#define NCOL (NX + 6)",
            "",
            "static void track(double *err, double *peak, double value, double ref)",
            "{",
            "    double d = fabs(value - ref);",
            "    if (d > *err) *err = d;",
            "    if (fabs(ref) > *peak) *peak = fabs(ref);",
            "}",
            "",
            "static void report(const char *name, double err, double peak)",
            "{",
            '    printf("%s max_abs_error %.17g peak %.17g relative %.17g\\n", name, err, peak,',
            "           peak > 0 ? err / peak : err);",
            "}",
            "",
            "int main(int argc, char **argv)",
            "{",
            '    const char *path = argc > 1 ? argv[1] : "golden.csv";',
            f"    static const {prefix}_params P = {prefix.upper()}_PARAMS;",
            f"    static const {cp}_model M = {cp.upper()}_MODEL;",
            f"    {prefix}_state s;",
            "    char line[4096];",
            "    double err[4] = {0, 0, 0, 0}, peak[4] = {0, 0, 0, 0};",
            "    long n = 0;",
            '    FILE *f = fopen(path, "r");',
            "    if (!f || !fgets(line, sizeof line, f)) {",
            '        fprintf(stderr, "cannot read %s\\n", path);',
            "        return 1;",
            "    }",
            f"    {prefix}_init(&s, &P);",
            "    while (fgets(line, sizeof line, f)) {",
            "        double v[NCOL];",
            f"        {real} x[NX];",
            "        char *at = line;",
            "        int j;",
            "        for (j = 0; j < NCOL; ++j) {",
            "            v[j] = strtod(at, &at);",
            "            if (*at == ',') ++at;",
            "        }",
            f"        for (j = 0; j < NX; ++j) x[j] = ({real})v[1 + j];",
            "        {",
            f"            {real} u = ({real})v[NX + 1];",
            f"            {real} y = ({real})v[NX + 2], m1 = ({real})v[NX + 3], "
            f"m2 = ({real})v[NX + 4];",
            f"            {real} estimate = {prefix}_estimate(&s, &P"
            + "".join(f", x[{j}]" for j in estimate_reads)
            + ");",
            "            track(&err[0], &peak[0], estimate, v[NX + 5]);",
            f"            track(&err[1], &peak[1], {cp}_output(&M, x), v[NX + 2]);",
            f"            track(&err[2], &peak[2], {cp}_m1(&M, x), v[NX + 3]);",
            f"            track(&err[3], &peak[3], {cp}_m2(&M, x, u), v[NX + 4]);",
            f"            {prefix}_update(&s, &P, y, m1, m2);",
            "        }",
            "        ++n;",
            "    }",
            "    fclose(f);",
            '    printf("samples %ld\\n", n);',
            '    report("F_hat", err[0], peak[0]);',
            '    report("y", err[1], peak[1]);',
            '    report("m1", err[2], peak[2]);',
            '    report("m2", err[3], peak[3]);',
            "    return n > 0 ? 0 : 1;",
            "}",
            "",
        ]
    )
