"""Translate a traced JAX function (a jaxpr on scalars and small vectors) into C99 statements.

The generator never re-implements an estimator: it runs :func:`jax.make_jaxpr` on the
estimator's own Python (its ``update``, ``estimate``, ``init``, a plant's channel functions)
and writes one C statement per elementwise primitive of the trace, in the trace's order, so
the C computes the same sequence of floating-point operations as the JAX code it came from.
Nested calls (``jit``, ``custom_jvp_call``, ``custom_vjp_call``) are inlined; small vectors
(``stack``, ``slice``, ``squeeze``, ``broadcast_in_dim``, ``concatenate``, ``reshape``) are
unrolled to scalars at generation time. A primitive without a C translation raises
:class:`UnsupportedPrimitive` naming it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


class UnsupportedPrimitive(ValueError):
    """A traced function uses a JAX primitive that has no C translation here."""


@dataclasses.dataclass(frozen=True)
class Expr:
    """A C expression of one scalar: its text, its C type and the local variables it reads."""

    text: str
    ctype: str  # "real" (the chosen float type) or "int"
    deps: frozenset = frozenset()


@dataclasses.dataclass
class Program:
    """The statements of one C function body under construction.

    Args:
        real: the C floating type, ``"double"`` or ``"float"``.
        prefix: prefix of the local variables' names.
    """

    real: str
    prefix: str = "t"
    statements: list = dataclasses.field(default_factory=list)  # (name, ctype, text, deps)

    def literal(self, value, dtype) -> Expr:
        dtype = np.dtype(dtype)
        if dtype == np.bool_ or np.issubdtype(dtype, np.integer):
            return Expr(str(int(value)), "int")
        return Expr(real_literal(float(value), self.real), "real")

    def local(self, text: str, ctype: str, deps: frozenset) -> Expr:
        name = f"{self.prefix}{len(self.statements)}"
        self.statements.append((name, ctype, text, deps))
        return Expr(name, ctype, frozenset({name}))

    def body(self, outputs: list[Expr], indent: str = "    ") -> list[str]:
        """The declarations the ``outputs`` need, in order (dead statements dropped: C
        compilers warn of unused variables)."""
        live: set[str] = set()
        for e in outputs:
            live |= e.deps
        for name, _, _, deps in reversed(self.statements):
            if name in live:
                live |= deps
        lines = []
        for name, ctype, text, _ in self.statements:
            if name in live:
                ctype = self.real if ctype == "real" else ctype
                lines.append(f"{indent}const {ctype} {name} = {text};")
        return lines


def real_literal(value: float, real: str) -> str:
    """``value`` as a C literal of type ``real`` that reads back exactly (float64 ``repr``)."""
    suffix = "f" if real == "float" else ""
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        inf = "HUGE_VALF" if real == "float" else "HUGE_VAL"
        return inf if value > 0 else f"(-{inf})"
    text = repr(float(value))
    if "e" not in text and "." not in text:
        text += ".0"
    return f"({text}{suffix})" if text.startswith("-") else text + suffix


# Unary functions of <math.h>: primitive -> C99 name (the float variant adds "f").
_UNARY_MATH = {
    "exp": "exp",
    "expm1": "expm1",
    "log": "log",
    "log1p": "log1p",
    "tanh": "tanh",
    "sinh": "sinh",
    "cosh": "cosh",
    "sqrt": "sqrt",
    "cbrt": "cbrt",
    "sin": "sin",
    "cos": "cos",
    "tan": "tan",
    "asin": "asin",
    "acos": "acos",
    "atan": "atan",
    "asinh": "asinh",
    "acosh": "acosh",
    "atanh": "atanh",
    "floor": "floor",
    "ceil": "ceil",
    "erf": "erf",
    "erfc": "erfc",
    "exp2": "exp2",
}
_BINARY_OP = {"add": "+", "sub": "-", "mul": "*", "div": "/"}
_COMPARE = {"lt": "<", "le": "<=", "gt": ">", "ge": ">=", "eq": "==", "ne": "!="}
_LOGIC = {"and": "&", "or": "|", "xor": "^"}
_STRUCTURAL = ("pjit", "jit", "closed_call", "core_call", "remat", "checkpoint")
_CUSTOM = ("custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr")  # the primal inlined
_CASTS = ("convert_element_type", "copy", "copy_p", "reduce_precision", "optimization_barrier")


def _fn(program: Program, name: str) -> str:
    return name + "f" if program.real == "float" else name


def _ctype_of(aval) -> str:
    dtype = np.dtype(aval.dtype)
    return "real" if np.issubdtype(dtype, np.floating) else "int"


def translate(program: Program, closed_jaxpr, inputs: list) -> list:
    """Emit the statements of ``closed_jaxpr`` applied to ``inputs``.

    Args:
        program: where the statements go.
        closed_jaxpr: from :func:`jax.make_jaxpr`.
        inputs: one value per input variable: an :class:`Expr` for a scalar, a NumPy object
            array of :class:`Expr` for a vector.

    Returns:
        One value per output variable, of the same kinds.

    Raises:
        UnsupportedPrimitive: a primitive with no C translation, named.
    """
    jaxpr = closed_jaxpr.jaxpr
    consts = [_constant(program, c) for c in closed_jaxpr.consts]
    return _eval(program, jaxpr, consts, inputs)


def _constant(program: Program, value):
    array = np.asarray(value)
    if array.shape == ():
        return program.literal(array.item(), array.dtype)
    out = np.empty(array.shape, object)
    for index in np.ndindex(array.shape):
        out[index] = program.literal(array[index].item(), array.dtype)
    return out


def _eval(program: Program, jaxpr, consts: list, inputs: list) -> list:
    env: dict = {}

    def read(v):
        if hasattr(v, "val"):  # a Literal
            return _constant(program, v.val)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = c
    for v, x in zip(jaxpr.invars, inputs, strict=True):
        env[v] = x
    for eqn in jaxpr.eqns:
        args = [read(v) for v in eqn.invars]
        outs = _apply(program, eqn, args)
        for v, o in zip(eqn.outvars, outs, strict=True):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _inner(params):
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        if key in params:
            return params[key]
    return None


def _apply(program: Program, eqn, args: list) -> list:
    name = eqn.primitive.name
    params = eqn.params
    if name in _STRUCTURAL or name in _CUSTOM:
        inner = _inner(params)
        if inner is None:
            raise UnsupportedPrimitive(f"primitive {name!r}: no inner jaxpr to inline")
        if hasattr(inner, "consts"):
            consts = [_constant(program, c) for c in inner.consts]
            return _eval(program, inner.jaxpr, consts, args)
        return _eval(program, inner, [], args)
    if name in _VECTOR:
        return [_VECTOR[name](eqn, args)]
    outs = eqn.outvars
    shape = tuple(outs[0].aval.shape)
    if len(outs) != 1:
        raise UnsupportedPrimitive(f"primitive {name!r} (several outputs) has no C translation")
    ctype = _ctype_of(outs[0].aval)
    if shape == ():
        return [_scalar(program, name, params, args, ctype)]
    # Elementwise over a small vector: one statement per element.
    out = np.empty(shape, object)
    for index in np.ndindex(shape):
        elements = [a[index] if isinstance(a, np.ndarray) else a for a in args]
        out[index] = _scalar(program, name, params, elements, ctype)
    return [out]


def _scalar(program: Program, name: str, params, args: list, ctype: str) -> Expr:
    deps = frozenset().union(*(a.deps for a in args)) if args else frozenset()
    t = [a.text for a in args]

    def emit(text, kind=ctype):
        return program.local(text, kind, deps)

    if name in _BINARY_OP:
        return emit(f"{t[0]} {_BINARY_OP[name]} {t[1]}")
    if name in _COMPARE:
        return emit(f"{t[0]} {_COMPARE[name]} {t[1]}", "int")
    if name in _LOGIC:
        return emit(f"{t[0]} {_LOGIC[name]} {t[1]}", "int")
    if name == "not":
        return emit(f"!{t[0]}", "int")
    if name == "neg":
        return emit(f"-{t[0]}")
    if name in _UNARY_MATH:
        return emit(f"{_fn(program, _UNARY_MATH[name])}({t[0]})")
    if name == "abs":
        return emit(f"{_fn(program, 'fabs')}({t[0]})" if ctype == "real" else f"abs({t[0]})")
    if name == "sign":
        zero = program.literal(0.0, np.float64).text
        return emit(
            f"({t[0]} > {zero}) - ({t[0]} < {zero})"
            if ctype == "int"
            else f"({program.real})(({t[0]} > {zero}) - ({t[0]} < {zero}))"
        )
    if name == "rsqrt":
        return emit(f"{program.literal(1.0, np.float64).text} / {_fn(program, 'sqrt')}({t[0]})")
    if name == "square":
        return emit(f"{t[0]} * {t[0]}")
    if name == "logistic":
        one = program.literal(1.0, np.float64).text
        return emit(f"{one} / ({one} + {_fn(program, 'exp')}(-{t[0]}))")
    if name == "pow":
        return emit(f"{_fn(program, 'pow')}({t[0]}, {t[1]})")
    if name == "integer_pow":
        return _integer_pow(program, args[0], int(params["y"]), deps)
    if name == "atan2":
        return emit(f"{_fn(program, 'atan2')}({t[0]}, {t[1]})")
    if name in ("max", "min"):
        if ctype == "real":
            return emit(f"{_fn(program, 'f' + name)}({t[0]}, {t[1]})")
        op = ">" if name == "max" else "<"
        return emit(f"({t[0]} {op} {t[1]}) ? {t[0]} : {t[1]}")
    if name == "select_n":
        # select_n(which, *cases) is cases[which].
        which, cases = t[0], t[1:]
        if len(cases) == 2:
            return emit(f"{which} ? {cases[1]} : {cases[0]}")
        text = cases[-1]
        for i in range(len(cases) - 2, -1, -1):
            text = f"({which} == {i}) ? {cases[i]} : ({text})"
        return emit(text)
    if name == "clamp":
        lo, x, hi = t
        return emit(f"{_fn(program, 'fmin')}({_fn(program, 'fmax')}({x}, {lo}), {hi})")
    if name == "round":
        # rounding_method 0: half away from zero (C round); 1: half to even (C rint in the
        # default rounding mode).
        method = int(params.get("rounding_method", 0))
        return emit(f"{_fn(program, 'rint' if method == 1 else 'round')}({t[0]})")
    if name in _CASTS:
        source = args[0]
        if source.ctype == ctype:
            return source
        if ctype == "int":
            return emit(f"(int)({t[0]})", "int")
        return emit(f"({program.real})({t[0]})")
    if name in ("stop_gradient",):
        return args[0]
    raise UnsupportedPrimitive(
        f"JAX primitive {name!r} has no C translation (supported: elementwise arithmetic, "
        "exp/log/tanh/sqrt/pow and the other <math.h> functions, comparisons, select_n, "
        "min/max, casts, and stack/slice/squeeze on small vectors)"
    )


def _integer_pow(program: Program, x: Expr, y: int, deps) -> Expr:
    if y == 0:
        return program.literal(1.0, np.float64)
    # The same sequence of products as XLA's integer power (repeated squaring).
    n, base, acc = abs(y), x, None
    while n:
        if n & 1:
            acc = base if acc is None else program.local(f"{acc.text} * {base.text}", "real", deps)
        n >>= 1
        if n:
            base = program.local(f"{base.text} * {base.text}", "real", deps)
    if y < 0:
        one = program.literal(1.0, np.float64).text
        acc = program.local(f"{one} / {acc.text}", "real", deps)
    return acc


def _as_array(value, shape=()):
    if isinstance(value, np.ndarray):
        return value
    out = np.empty(shape, object)
    for index in np.ndindex(shape):
        out[index] = value
    return out


def _vector_stack(eqn, args):
    arrays = [_as_array(a) for a in args]
    return np.stack(arrays, axis=int(eqn.params["axis"]))


def _vector_slice(eqn, args):
    p = eqn.params
    index = tuple(
        slice(start, stop, step)
        for start, stop, step in zip(
            p["start_indices"],
            p["limit_indices"],
            p["strides"] or (1,) * len(p["start_indices"]),
            strict=True,
        )
    )
    return _as_array(args[0])[index]


def _vector_squeeze(eqn, args):
    out = np.squeeze(_as_array(args[0]), axis=tuple(eqn.params["dimensions"]))
    return out.item() if out.shape == () else out


def _vector_reshape(eqn, args):
    out = _as_array(args[0]).reshape(tuple(eqn.params["new_sizes"]))
    return out.item() if out.shape == () else out


def _vector_broadcast(eqn, args):
    p = eqn.params
    source = _as_array(args[0])
    shape = tuple(p["shape"])
    expanded_shape = [1] * len(shape)
    for i, d in enumerate(p["broadcast_dimensions"]):
        expanded_shape[d] = source.shape[i]
    out = np.broadcast_to(source.reshape(expanded_shape), shape).copy()
    return out.item() if out.shape == () else out


def _vector_concatenate(eqn, args):
    return np.concatenate([_as_array(a, (1,)) for a in args], axis=int(eqn.params["dimension"]))


_VECTOR = {
    "stack": _vector_stack,
    "slice": _vector_slice,
    "squeeze": _vector_squeeze,
    "reshape": _vector_reshape,
    "broadcast_in_dim": _vector_broadcast,
    "concatenate": _vector_concatenate,
}
