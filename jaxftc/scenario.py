"""The scenario: one typed, frozen, validated configuration (TOML + ``section.key=value``).

Defaults are the paper's, with MODEL.md's choices where the paper is silent. Validation happens
here, at the boundary, before anything is compiled: every bad value raises :class:`ScenarioError`
with one line naming the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import friction as _friction

LUGRE_MAX_SPEED = 0.5  # m/s: cart speed up to which the LuGre integration must be stable


class ScenarioError(ValueError):
    """A configuration value is invalid; the message names the field, the value and the rule."""


def _spec(
    default,
    kind,
    *,
    low=None,
    high=None,
    low_open=False,
    choices=None,
    length=None,
    optional=False,
    allow_inf=False,
    doc="",
):
    return field(
        default=default,
        metadata=dict(
            kind=kind,
            low=low,
            high=high,
            low_open=low_open,
            choices=choices,
            length=length,
            optional=optional,
            allow_inf=allow_inf,
            doc=doc,
        ),
    )


def _pos(default, doc, **kw):
    return _spec(default, float, low=0.0, low_open=True, doc=doc, **kw)


def _nonneg(default, doc, **kw):
    return _spec(default, float, low=0.0, doc=doc, **kw)


@dataclass(frozen=True)
class Simulation:
    duration: float = _pos(40.0, "run length, s")
    sample_time: float = _pos(1e-3, "controller, filter and compensator sample time T_s, s")
    substeps: int = _spec(1, int, low=1, doc="RK4 steps of the plant per sample")
    seed: int = _spec(0, int, low=0, doc="PRNG seed of noise and disturbance")
    dtype: str = _spec("float64", str, choices=("float32", "float64"), doc="floating-point type")
    divergence_angle: float = _pos(
        math.inf,
        "|pole angle| (rad) past which a run is declared diverged and frozen",
        allow_inf=True,
    )
    divergence_position: float = _pos(
        math.inf,
        "|cart position| (m) past which a run is declared diverged and frozen",
        allow_inf=True,
    )


@dataclass(frozen=True)
class Body:
    cart_mass: float = _pos(1.0, "M, kg")
    pole_mass: float = _pos(0.1, "m (point mass at the pole tip), kg")
    pole_length: float = _pos(0.3, "L, m")
    gravity: float = _pos(9.81, "g, m/s^2")


@dataclass(frozen=True)
class Friction:
    model: str = _spec("stribeck", str, choices=_friction.MODELS, doc="plant friction model")
    coulomb: float = _nonneg(0.25, "Fc, N")
    static: float = _nonneg(0.4, "Fs (breakaway), N")
    viscous: float = _nonneg(0.6, "Fv, N s/m")
    stribeck_velocity: float = _pos(0.02, "vs, m/s")
    smoothing: float = _nonneg(0.0, "eps: sign(v) -> tanh(v/eps) when > 0 (gradients), m/s")
    lugre_stiffness: float = _pos(1e4, "LuGre sigma0, N/m (stiff: needs substeps >= 8 at 1 ms)")
    lugre_damping: float = _nonneg(100.0, "LuGre sigma1, N s/m")


@dataclass(frozen=True)
class Filter:
    forgetting_factor: float = _pos(12.0, "beta, 1/s (paper)")
    bandwidth: float = _pos(8.8, "lambda of the low-pass filters 1/(s+lambda), rad/s (paper)")
    initial_covariance: float = _pos(1.0, "P0")
    max_covariance: float = _pos(math.inf, "upper bound on P (inf = none)", allow_inf=True)


@dataclass(frozen=True)
class Controller:
    state_weight: tuple = _spec(
        (10.0, 10.0, 10.0, 10.0), tuple, low=0.0, length=4, doc="diagonal of Q"
    )
    input_weight: float = _pos(1.0, "R")


COMPENSATORS = ("none", "nlga", "model", "oracle")


@dataclass(frozen=True)
class Compensator:
    kind: str = _spec("nlga", str, choices=COMPENSATORS, doc="friction compensator")
    switch_on: float = _nonneg(20.0, "time the compensation is switched on, s")
    model_coulomb: float | None = _nonneg(
        None, "Fc of the model-based compensator (default: the plant's)", optional=True
    )
    model_viscous: float | None = _nonneg(
        None, "Fv of the model-based compensator (default: the plant's)", optional=True
    )
    model_bandwidth: float | None = _pos(
        None,
        "velocity low-pass bandwidth of the model-based "
        "compensator, rad/s (default: filter.bandwidth)",
        optional=True,
    )


REFERENCES = ("sawtooth", "sine", "square", "constant")


@dataclass(frozen=True)
class Reference:
    kind: str = _spec("sawtooth", str, choices=REFERENCES, doc="cart position reference")
    amplitude: float = _spec(0.2, float, doc="peak-to-peak (sawtooth, square) or peak (sine), m")
    period: float = _pos(10.0, "s")
    offset: float = _spec(0.0, float, doc="m")


@dataclass(frozen=True)
class Noise:
    state_std: tuple = _spec(
        (1e-4, 1e-2, 1e-3, 1e-2),
        tuple,
        low=0.0,
        length=4,
        doc="white measurement noise std per sample [m, m/s, rad, rad/s]",
    )


@dataclass(frozen=True)
class Disturbance:
    std: float = _nonneg(5e-3, "white pivot torque std, held per sample, N m")


@dataclass(frozen=True)
class Initial:
    state: tuple = _spec((0.0, 0.0, 0.0, 0.0), tuple, length=4, doc="plant state at t = 0")


@dataclass(frozen=True)
class Metrics:
    window_start: float | None = _nonneg(
        None, "metrics window start, s (default: compensator.switch_on)", optional=True
    )
    window_stop: float | None = _pos(
        None, "metrics window end, s (default: duration)", optional=True
    )


_PLANT_DEFAULT = Body(cart_mass=1.1, pole_mass=0.11)


@dataclass(frozen=True)
class Scenario:
    """The full configuration of one closed-loop run. Build it with :meth:`from_dict`/:func:`load`
    (validated); ``Scenario()`` is the paper's default."""

    simulation: Simulation = field(default_factory=Simulation)
    plant: Body = field(default_factory=lambda: _PLANT_DEFAULT)
    nominal: Body = field(default_factory=Body)
    friction: Friction = field(default_factory=Friction)
    filter: Filter = field(default_factory=Filter)
    controller: Controller = field(default_factory=Controller)
    compensator: Compensator = field(default_factory=Compensator)
    reference: Reference = field(default_factory=Reference)
    noise: Noise = field(default_factory=Noise)
    disturbance: Disturbance = field(default_factory=Disturbance)
    initial: Initial = field(default_factory=Initial)
    metrics: Metrics = field(default_factory=Metrics)

    # -- derived values -------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return int(round(self.simulation.duration / self.simulation.sample_time))

    @property
    def window(self) -> tuple[float, float]:
        start = self.metrics.window_start
        stop = self.metrics.window_stop
        return (
            self.compensator.switch_on if start is None else start,
            self.simulation.duration if stop is None else stop,
        )

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Scenario:
        """Validated scenario from nested ``{section: {key: value}}``; missing keys default."""
        if not isinstance(data, Mapping):
            raise ScenarioError(f"scenario must be a table of sections, got {type(data).__name__}")
        sections = {}
        for f in dataclasses.fields(cls):
            sections[f.name] = f.default_factory()
        for name, values in data.items():
            if name not in sections:
                raise ScenarioError(f"unknown section [{name}] (allowed: {', '.join(sections)})")
            if not isinstance(values, Mapping):
                raise ScenarioError(f"[{name}] must be a table of key = value, got {values!r}")
            sections[name] = _section_from(sections[name], name, values)
        scenario = cls(**sections)
        _check_consistency(scenario)
        return scenario

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain dict (JSON- and TOML-ready; ``None`` marks 'follow the default')."""
        return {
            f.name: {
                k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(getattr(self, f.name)).items()
            }
            for f in dataclasses.fields(self)
        }

    def with_overrides(self, overrides: Iterable[str] | Mapping[str, Any]) -> Scenario:
        """New validated scenario with ``section.key=value`` overrides (TOML values)."""
        data = self.to_dict()
        items = (
            overrides.items() if isinstance(overrides, Mapping) else map(parse_override, overrides)
        )
        for dotted, value in items:
            section, key = _split_key(dotted)
            if section not in data:
                raise ScenarioError(f"unknown section in {dotted!r} (allowed: {', '.join(data)})")
            if key not in data[section]:
                raise ScenarioError(
                    f"unknown key {dotted!r} (allowed in [{section}]: {', '.join(data[section])})"
                )
            data[section][key] = value
        return Scenario.from_dict(data)

    def to_toml(self, comments: bool = True) -> str:
        """The scenario as TOML that :func:`load` reads back to an equal scenario."""
        lines = []
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            lines.append(f"[{f.name}]")
            for sf in dataclasses.fields(section):
                value = getattr(section, sf.name)
                doc = sf.metadata.get("doc", "")
                note = f"  # {doc}" if comments and doc else ""
                if value is None:
                    lines.append(f"# {sf.name} = ...{note}")
                else:
                    lines.append(f"{sf.name} = {toml_value(value)}{note}")
            lines.append("")
        return "\n".join(lines)


def _split_key(dotted: str) -> tuple[str, str]:
    parts = dotted.split(".")
    if len(parts) != 2 or not all(parts):
        raise ScenarioError(f"override key {dotted!r} must be section.key, e.g. filter.bandwidth")
    return parts[0], parts[1]


def parse_override(text: str) -> tuple[str, Any]:
    """``'section.key=value'`` -> ``('section.key', value)``; the value is read as TOML, and
    as a bare string when it is not valid TOML (so ``friction.model=lugre`` works)."""
    if "=" not in text:
        raise ScenarioError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    _split_key(key)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def toml_value(value: Any) -> str:
    """``value`` (bool, int, float incl. inf, str, list) written as a TOML value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _section_from(default_section, name: str, values: Mapping[str, Any]):
    fields = {f.name: f for f in dataclasses.fields(default_section)}
    updates = {}
    for key, value in values.items():
        if key not in fields:
            raise ScenarioError(
                f"unknown key '{name}.{key}' (allowed in [{name}]: {', '.join(fields)})"
            )
        updates[key] = _coerce(f"{name}.{key}", value, fields[key].metadata)
    return dataclasses.replace(default_section, **updates)


def _describe(meta) -> str:
    if meta["choices"]:
        return "one of " + ", ".join(meta["choices"])
    parts = []
    if meta["low"] is not None:
        parts.append(("> " if meta["low_open"] else ">= ") + f"{meta['low']:g}")
    if meta["high"] is not None:
        parts.append(f"<= {meta['high']:g}")
    rule = " and ".join(parts) if parts else "finite"
    if meta["allow_inf"]:
        rule += " (inf allowed)"
    return rule


def _number(path: str, value: Any, meta, integer: bool):
    what = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{path} = {value!r}: must be {what} ({_describe(meta)})")
    if integer:
        if isinstance(value, float):
            if not value.is_integer():
                raise ScenarioError(f"{path} = {value!r}: must be an integer ({_describe(meta)})")
            value = int(value)
    else:
        value = float(value)
        if math.isnan(value) or (math.isinf(value) and not meta["allow_inf"]):
            raise ScenarioError(f"{path} = {value!r}: must be finite ({_describe(meta)})")
    low, high = meta["low"], meta["high"]
    if low is not None and (value < low or (meta["low_open"] and value == low)):
        raise ScenarioError(f"{path} = {value!r}: must be {_describe(meta)}")
    if high is not None and value > high:
        raise ScenarioError(f"{path} = {value!r}: must be {_describe(meta)}")
    return value


def _coerce(path: str, value: Any, meta):
    kind = meta["kind"]
    if value is None:
        if meta["optional"]:
            return None
        raise ScenarioError(f"{path} = None: a value is required ({_describe(meta)})")
    if kind is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{path} = {value!r}: must be a string, {_describe(meta)}")
        if meta["choices"] and value not in meta["choices"]:
            raise ScenarioError(f"{path} = {value!r}: must be {_describe(meta)}")
        return value
    if kind is tuple:
        n = meta["length"]
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ScenarioError(
                f"{path} = {value!r}: must be a list of {n} numbers ({_describe(meta)})"
            )
        return tuple(_number(f"{path}[{i}]", v, meta, False) for i, v in enumerate(value))
    return _number(path, value, meta, kind is int)


def _check_consistency(s: Scenario) -> None:
    sim = s.simulation
    if not sim.sample_time < sim.duration:
        raise ScenarioError(
            f"simulation.sample_time = {sim.sample_time!r}: must be below simulation.duration "
            f"= {sim.duration!r}"
        )
    ratio = sim.duration / sim.sample_time
    if abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise ScenarioError(
            f"simulation.duration = {sim.duration!r}: must be a whole number of sample times "
            f"(sample_time = {sim.sample_time!r})"
        )
    fr = s.friction
    if fr.model == "lugre":
        # Explicit RK4 on the bristle state dz/dt = v - sigma0 |v| z / g(v) is stable while
        # h sigma0 |v| / g(v) < 2.78; we ask for it up to |v| = LUGRE_MAX_SPEED with a margin.
        h_max = 2.5 * max(min(fr.coulomb, fr.static), 1e-9) / (fr.lugre_stiffness * LUGRE_MAX_SPEED)
        need = math.ceil(sim.sample_time / h_max)
        if sim.substeps < need:
            raise ScenarioError(
                f"simulation.substeps = {sim.substeps!r}: friction.model = 'lugre' with "
                f"lugre_stiffness = {fr.lugre_stiffness!r} needs substeps >= {need} at "
                f"sample_time = {sim.sample_time!r} (RK4 stability of the bristle state up to "
                f"|v| = {LUGRE_MAX_SPEED} m/s)"
            )
    if s.compensator.switch_on > sim.duration:
        raise ScenarioError(
            f"compensator.switch_on = {s.compensator.switch_on!r}: must be <= simulation.duration"
            f" = {sim.duration!r}"
        )
    start, stop = s.window
    if stop > sim.duration:
        raise ScenarioError(
            f"metrics.window_stop = {stop!r}: must be <= simulation.duration = {sim.duration!r}"
        )
    if not start < stop:
        raise ScenarioError(
            f"metrics.window_start = {start!r}: must be below the window stop {stop!r}"
        )


def load(
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    extra_sections: Iterable[str] = (),
) -> tuple[Scenario, dict[str, dict[str, Any]]]:
    """Read a scenario TOML (or the defaults) and apply ``section.key=value`` overrides.

    Args:
        path: TOML file; ``None`` for the defaults.
        overrides: strings ``section.key=value``.
        extra_sections: section names owned by a tool built on jaxftc (``montecarlo``,
            ``tuning``): returned raw, with their overrides applied, for that tool to validate.

    Returns:
        ``(scenario, extras)`` where ``extras`` maps each extra section present to its table.
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ScenarioError(f"--config {str(p)!r}: file not found") from None
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(f"--config {str(p)!r}: not valid TOML ({e})") from None
    extra_names = tuple(extra_sections)
    extras = {k: dict(data.pop(k)) for k in list(data) if k in extra_names}
    scenario = Scenario.from_dict(data)
    own = []
    for text in overrides:
        key, value = parse_override(text)
        section, name = _split_key(key)
        if section in extra_names:
            extras.setdefault(section, {})[name] = value
        else:
            own.append((key, value))
    if own:
        scenario = scenario.with_overrides(dict(own))
    return scenario, extras
