"""The tuned estimator out to the controller that runs the machine: C code and python-control.

- :func:`write_c`: a self-contained C99 header and source of an estimator with the loop's
  gains (a state struct, a ``const`` parameter struct, ``init``, ``estimate``, ``update``; no
  allocation, no global state, only ``<math.h>``), the plant's channel functions (``y``,
  ``M1``, ``M2`` from the measured state and input), golden vectors from a jaxftc closed-loop
  run and a C test program that checks the code against them.
- :func:`statespace`: a linear estimator (``eso``, ``dob``, the steady-state ``kalman`` for a
  constant ``M1``) as a discrete :class:`control.StateSpace` (inputs ``y``, ``M2``; output
  ``F_hat``; ``dt`` the sample time); :func:`closed_loop`, the linearised frictionless loop
  under its LQR feedback; :func:`loop_gain`, that loop broken at the plant input, and
  :func:`compensated_loop_gain`, the sampled loop with a linear estimator compensating
  (margins: :func:`margins`);
  :func:`write_control`, both as NPZ.

The C is not a second implementation: every function is the estimator's own JAX code, traced
with :func:`jax.make_jaxpr` on scalars and translated primitive by primitive
(:mod:`jaxftc.export.jaxpr_c`); the state-space matrices are ``jax.jacfwd`` of its own
``update``. The golden vectors check the result. See docs/export.md.

Everything here computes in float64: enable it first
(``jax.config.update("jax_enable_x64", True)``) and build the loop in float64.
"""

from __future__ import annotations

from pathlib import Path

from .. import estimators
from .c import DTYPES as DTYPES
from .c import GOLDEN_DURATION as GOLDEN_DURATION
from .c import CEstimator as CEstimator
from .c import EstimatorModel as EstimatorModel
from .c import Golden as Golden
from .c import channel_files as channel_files
from .c import channel_trace as channel_trace
from .c import estimator_files as estimator_files
from .c import estimator_trace as estimator_trace
from .c import golden as golden
from .c import test_program as test_program
from .jaxpr_c import UnsupportedPrimitive as UnsupportedPrimitive
from .linear import LINEAR as LINEAR
from .linear import Margins as Margins
from .linear import NonlinearEstimator as NonlinearEstimator
from .linear import closed_loop as closed_loop
from .linear import compensated_loop_gain as compensated_loop_gain
from .linear import loop_gain as loop_gain
from .linear import margins as margins
from .linear import statespace as statespace
from .linear import steady_state as steady_state
from .linear import write_control as write_control

FORMATS = ("c", "control")
"""What :func:`check` accepts: C code, or python-control systems as NPZ."""


class ExportError(ValueError):
    """A request that cannot be exported (its message names the estimator and the rule)."""


def check(loop, kind: str, format: str = "c") -> None:
    """Refuse a request before anything is computed.

    Raises:
        ExportError: an unknown format or estimator, the oracle or ``none`` (nothing a
            controller can run), an estimator the loop's plant cannot use
            (:func:`jaxftc.estimators.check_channel`), or a non-linear estimator for
            ``"control"``.
    """
    if format not in FORMATS:
        raise ExportError(f"format {format!r}: not one of {', '.join(FORMATS)}")
    if kind not in estimators.kinds():
        raise ExportError(
            f"estimator {kind!r}: unknown (exportable: {', '.join(exportable(format))})"
        )
    e = estimators.get(kind)
    if e.runs == "never":
        raise ExportError(f"estimator {kind!r}: no compensation, nothing to export")
    if not e.buildable:
        raise ExportError(
            f"estimator {kind!r}: a reference that reads the true friction, which no "
            f"controller can (exportable: {', '.join(exportable(format))})"
        )
    if format == "control" and kind not in LINEAR:
        raise ExportError(
            f"estimator {kind!r}: not linear; the control format exports {', '.join(LINEAR)} "
            "(use the c format)"
        )
    from ..nlga import DesignError

    try:
        estimators.check_channel(kind, loop.config.plant, loop.params.nominal)
    except DesignError as err:
        raise ExportError(f"estimator {str(err).removeprefix('compensator.kind = ')}") from None


def exportable(format: str = "c") -> tuple[str, ...]:
    """The estimators :func:`check` accepts for ``format`` (the plant aside)."""
    if format == "control":
        return LINEAR
    return estimators.buildable()


def write_c(loop, kind: str, out, dtype: str = "float64", duration: float = GOLDEN_DURATION):
    """Write estimator ``kind`` of ``loop`` as C99 into directory ``out``.

    Files: ``jaxftc_<kind>.h``/``.c`` (the estimator with the loop's gains),
    ``jaxftc_<plant>_channel.h``/``.c`` (``y``, ``M1``, ``M2`` of the plant's nominal model),
    ``golden.csv`` (one closed-loop record of ``duration`` s with ``kind`` compensating: time,
    measured state, ``u``, ``y``, ``M1``, ``M2``, and jaxftc's ``F_hat``), ``test_<kind>.c``
    (runs the code on ``golden.csv`` and prints the largest errors).

    Args:
        loop: a float64 :class:`~jaxftc.rollout.ClosedLoop`.
        kind: the estimator.
        out: the directory (created).
        dtype: ``"float64"`` (``double``) or ``"float32"`` (``float``) in the C code; the golden
            vectors are float64 either way.
        duration: s, of the golden record.

    Returns:
        ``(paths, golden)``: the files written and the :class:`Golden` record.
    """
    check(loop, kind, "c")
    out = Path(out)
    model = EstimatorModel.from_loop(loop, kind)
    generated = estimator_files(model, dtype)
    files = dict(generated.files)
    files.update(channel_files(loop.config.plant, loop.params.nominal, dtype))
    record = golden(loop, kind, duration)
    files["golden.csv"] = record.csv(loop.config.plant.state_names)
    files[f"test_{kind}.c"] = test_program(kind, loop.config.plant, generated.estimate_reads, dtype)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in files.items():
        (out / name).write_text(text)
        paths.append(out / name)
    return paths, record
