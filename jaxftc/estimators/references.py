"""The two references every comparison carries: no compensation and the true friction.

``none`` applies nothing (the uncompensated loop); ``oracle`` applies the plant's true friction
force at the sample, an upper bound no controller can build (it reads a state no sensor
measures). Neither has gains.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

from jax import Array

from .base import Estimator, Sample


class NoParams(NamedTuple):
    """No gains."""


@dataclasses.dataclass(frozen=True)
class NoCompensation(Estimator):
    """``u = u_LQR``: nothing estimated, nothing applied."""

    name = "none"
    doc = "no compensation (the uncompensated loop)"
    runs = "never"
    color = "0.5"
    Params = NoParams


@dataclasses.dataclass(frozen=True)
class Oracle(Estimator):
    """The true friction force at the sample (a reference, not buildable)."""

    name = "oracle"
    doc = "the true friction force (a reference no controller can build)"
    runs = "always"
    buildable = False
    color = "C2"
    Params = NoParams

    def estimate(self, state, sample: Sample, coeffs) -> tuple[Array, tuple]:
        return sample.true_friction, state
