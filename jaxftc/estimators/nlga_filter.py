"""The paper's NLGA adaptive filter as an estimator (``compensator.kind = "nlga"``).

The equations and their discretisation are :mod:`jaxftc.adaptive_filter` (paper Eq. 11-12);
this class gives them the estimator protocol. Its gains are the scenario's ``[filter]``
section. It runs in every loop (``runs = "always"``): the metrics report its estimate whichever
compensator is applied.
"""

from __future__ import annotations

import dataclasses
import math

from .. import adaptive_filter as af
from .base import Estimator, Gain


@dataclasses.dataclass(frozen=True)
class NLGAFilter(Estimator):
    """Least squares with forgetting factor on the decoupled channel (paper Sec. 3)."""

    name = "nlga"
    doc = "the paper's NLGA adaptive filter (least squares with forgetting)"
    section = "filter"
    params_field = "filter"
    runs = "always"
    color = "C0"
    gains = (
        Gain("forgetting_factor", 12.0, "1/s (the paper: 12)", "beta"),
        Gain("bandwidth", 8.8, "rad/s (the paper: 8.8)", "lambda of the low-pass 1/(s+lambda)"),
        Gain("initial_covariance", 1.0, "", "P0", tuned=False),
        Gain(
            "max_covariance",
            math.inf,
            "",
            "upper bound on P (inf = none)",
            allow_inf=True,
            tuned=False,
        ),
    )
    Params = af.FilterParams

    def coefficients(self, params: af.FilterParams, sample_time) -> af.FilterCoefficients:
        return af.discretize(params, sample_time)

    def init(self, params: af.FilterParams, coeffs) -> af.FilterState:
        return af.init(params)

    def update(self, state, output, m1, m2, coeffs):
        return af.update(state, output, m1, m2, coeffs)

    def friction_estimate(self, state: af.FilterState):
        return af.friction_estimate(state)
