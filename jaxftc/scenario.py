"""The scenario: one typed, frozen, validated configuration (TOML + ``section.key=value``).

Defaults are the paper's, with docs/model.md's choices where the paper is silent. Validation happens
here, at the boundary, before anything is compiled: every bad value raises :class:`ScenarioError`
with one line naming the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import estimators as _estimators
from . import friction as _friction
from . import plants as _plants
from . import records as _records
from . import reference as _reference
from .fields import STATES, ScenarioError, printable, section_from, spec
from .fields import nonnegative as _nonneg
from .fields import positive as _pos
from .fields import spec as _spec

LUGRE_MAX_SPEED = 0.5  # m/s: sliding speed up to which the LuGre integration must be stable
DEFAULT_PLANT = "cart_pole"
MAX_STEPS = 2**32  # samples of a run: the per-sample noise keys are uint32 sample numbers

__all__ = ["DEFAULT_PLANT", "Scenario", "ScenarioError", "default", "load", "spec"]


@dataclass(frozen=True)
class Simulation:
    duration: float = _pos(40.0, "run length, s")
    sample_time: float = _pos(1e-3, "controller, filter and compensator sample time T_s, s")
    substeps: int = _spec(1, int, low=1, doc="RK4 steps of the plant per sample")
    seed: int = _spec(0, int, low=0, doc="PRNG seed of noise and disturbance")
    dtype: str = _spec("float64", str, choices=("float32", "float64"), doc="floating-point type")
    state_limit: tuple = _spec(
        (math.inf,) * 4,
        tuple,
        low=0.0,
        low_open=True,
        length=STATES,
        allow_inf=True,
        doc="|state| past which a run is declared diverged and frozen, per state (inf: none)",
    )


@dataclass(frozen=True)
class Friction:
    model: str = _spec("stribeck", str, choices=_friction.MODELS, doc="plant friction model")
    coulomb: float = _nonneg(0.25, "Fc, N (N m for a rotary plant)")
    static: float = _nonneg(0.4, "Fs (breakaway), N")
    viscous: float = _nonneg(0.6, "Fv, N per unit of sliding velocity")
    stribeck_velocity: float = _pos(0.02, "vs, sliding-velocity unit (m/s or rad/s)")
    smoothing: float = _nonneg(0.0, "eps: sign(v) -> tanh(v/eps) when > 0 (gradients)")
    lugre_stiffness: float = _pos(1e4, "LuGre sigma0, N/m (stiff: needs substeps >= 8 at 1 ms)")
    lugre_damping: float = _nonneg(100.0, "LuGre sigma1, N s/m")
    offset: float = _spec(0.0, float, doc="constant offset force added to the friction, N")


@dataclass(frozen=True)
class Controller:
    state_weight: tuple = _spec(
        (10.0, 10.0, 10.0, 10.0), tuple, low=0.0, length=STATES, doc="diagonal of the LQR Q"
    )
    input_weight: float = _pos(1.0, "LQR R")
    gain: tuple | None = _spec(
        None,
        tuple,
        length=STATES,
        optional=True,
        doc="explicit state feedback K of u = -K (x - x_ref) (default: the LQR gain)",
    )
    max_input: float = _pos(
        math.inf, "saturation |u| <= max_input of the applied input (inf: none)", allow_inf=True
    )
    input: str = _spec(
        "feedback",
        str,
        choices=("feedback", "recorded"),
        doc="u from the state feedback and the compensator, or the record's input (open loop)",
    )


def _gain_field(g: _estimators.Gain):
    """The scenario field of an estimator's gain (its rule, unit and default)."""
    if g.default is not None:
        note = ""
    elif g.follows is not None:
        note = f" (default: {g.follows})"
    else:
        note = " (default: derived at build, see docs/model.md)"
    doc = (f"{g.doc}, {g.unit}" if g.unit else g.doc) + note
    optional = g.default is None
    if g.real:
        return _spec(g.default, float, optional=optional, allow_inf=g.allow_inf, doc=doc)
    rule = _nonneg if g.nonnegative else _pos
    return rule(g.default, doc, optional=optional, allow_inf=g.allow_inf)


def _gain_fields(section: str) -> list:
    """``(key, type, field)`` of every scenario key of the estimators whose gains live in
    ``section`` (:attr:`jaxftc.estimators.Estimator.section`)."""
    out = []
    for name in _estimators.in_section(section):
        e = _estimators.get(name)
        for g in e.gains:
            if g.scenario:
                out.append((f"{e.key_prefix}{g.name}", float, _gain_field(g)))
    return out


@functools.cache
def _section_class(section: str, registry: tuple) -> type:
    fixed = []
    if section == "compensator":
        kind = _spec("nlga", str, choices=_estimators.kinds, doc="friction compensator")
        fixed = [
            ("kind", str, kind),
            ("switch_on", float, _nonneg(20.0, "time the compensation is switched on, s")),
        ]
    title = "".join(w.title() for w in section.split("_"))
    return dataclasses.make_dataclass(title, [*fixed, *_gain_fields(section)], frozen=True)


def section_class(section: str) -> type:
    """The dataclass of scenario section ``section`` whose keys come from the estimator
    registry: ``[filter]`` (the NLGA filter's gains), ``[compensator]`` (``kind``,
    ``switch_on`` and the model-based compensator's ``model_*``), and each channel estimator's
    own section (:func:`jaxftc.estimators.own_sections`)."""
    return _section_class(section, _estimators.kinds())


def estimator_section(name: str) -> type:
    """The section dataclass holding the gains of estimator ``name`` (a gain whose default is
    derived at build from the plant and the scenario, or follows another key, is ``None``)."""
    return section_class(_estimators.get(name).scenario_section)


def _default_filter():
    return section_class("filter")()


def _default_compensator():
    return section_class("compensator")()


def _default_estimator_gains() -> tuple:
    return tuple((name, section_class(name)()) for name in _estimators.own_sections())


REFERENCES = _reference.KINDS


@dataclass(frozen=True)
class Reference:
    kind: str = _spec("sawtooth", str, choices=REFERENCES, doc="reference of the tracked output")
    amplitude: float = _spec(
        0.2, float, doc="peak-to-peak (sawtooth, square) or peak (sine), output unit"
    )
    period: float = _pos(10.0, "s")
    offset: float = _spec(0.0, float, doc="output unit")
    feedforward: bool = _spec(
        False, bool, doc="reference velocity in the reference state (velocity feedforward)"
    )


@dataclass(frozen=True)
class Record:
    file: str | None = _spec(
        None,
        str,
        optional=True,
        doc="recorded run (CSV, NPZ, EMPS .mat) for reference.kind = "
        "'recorded' or controller.input = 'recorded' (jaxftc.records)",
    )
    format: str = _spec("auto", str, choices=_records.FORMATS, doc="auto: by the file's suffix")
    time: str = _spec("t", str, doc="column of the sample times, s")
    output: str = _spec("y", str, doc="column of the measured tracked output")
    input: str = _spec("u", str, doc="column of the applied input")
    reference: str = _spec("r", str, doc="column of the reference")
    input_gain: float = _spec(1.0, float, doc="input = input_gain * column (e.g. N/V)")
    start: float = _nonneg(0.0, "window of the record kept: from start, s")
    stop: float | None = _pos(None, "window end, s (default: the record's end)", optional=True)

    def load(self):
        """The :class:`jaxftc.records.Record` this section names (read once per file state)."""
        if self.file is None:
            raise ScenarioError("record.file: not set (name the recorded run)")
        return _load_record(self, *_file_state(self.file))


def _file_state(path: str) -> tuple:
    try:
        st = Path(path).stat()
    except OSError:
        return (None, None)
    return (st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _load_record(section: Record, mtime, size):
    # The section's keys are jaxftc.records.load's keyword arguments.
    options = dataclasses.asdict(section)
    return _records.load(options.pop("file"), **options)


@dataclass(frozen=True)
class Noise:
    state_std: tuple = _spec(
        (1e-4, 1e-2, 1e-3, 1e-2),
        tuple,
        low=0.0,
        length=STATES,
        doc="white measurement noise std per sample and state (state units)",
    )


@dataclass(frozen=True)
class Disturbance:
    std: float = _nonneg(5e-3, "white disturbance std, held per sample (the plant's unit of d)")


@dataclass(frozen=True)
class Initial:
    state: tuple = _spec((0.0, 0.0, 0.0, 0.0), tuple, length=STATES, doc="plant state at t = 0")


@dataclass(frozen=True)
class Metrics:
    window_start: float | None = _nonneg(
        None, "metrics window start, s (default: compensator.switch_on)", optional=True
    )
    window_stop: float | None = _pos(
        None, "metrics window end, s (default: duration)", optional=True
    )


@functools.cache
def plant_sections(plant: _plants.Plant) -> tuple[type, type]:
    """The ``[plant]`` and ``[nominal]`` section dataclasses of ``plant`` (its own keys;
    ``[plant]`` also has ``kind``), with the plant's defaults."""

    def param(q: _plants.Parameter, value: float):
        rule = _nonneg if q.nonnegative else _pos
        return rule(value, f"{q.doc}, {q.unit}")

    kind = ("kind", str, _spec(plant.name, str, doc="which plant (jaxftc scenario --plant NAME)"))
    simulated = [
        (q.name, float, param(q, q.default if q.plant_default is None else q.plant_default))
        for q in plant.parameters
    ]
    nominal = [(q.name, float, param(q, q.default)) for q in plant.parameters]
    title = "".join(w.title() for w in plant.name.split("_"))
    return (
        dataclasses.make_dataclass(f"{title}Plant", [kind, *simulated], frozen=True),
        dataclasses.make_dataclass(f"{title}Nominal", nominal, frozen=True),
    )


def _default_plant_section():
    return plant_sections(_plants.get(DEFAULT_PLANT))[0]()


def _default_nominal_section():
    return plant_sections(_plants.get(DEFAULT_PLANT))[1]()


@dataclass(frozen=True)
class Scenario:
    """The full configuration of one closed-loop run. Build it with :meth:`from_dict`/:func:`load`
    (validated) or :func:`default` (a plant's defaults); ``Scenario()`` is the paper's default
    (the paper's cart-pole)."""

    simulation: Simulation = field(default_factory=Simulation)
    plant: Any = field(default_factory=_default_plant_section)
    nominal: Any = field(default_factory=_default_nominal_section)
    friction: Friction = field(default_factory=Friction)
    filter: Any = field(default_factory=_default_filter)
    controller: Controller = field(default_factory=Controller)
    compensator: Any = field(default_factory=_default_compensator)
    reference: Reference = field(default_factory=Reference)
    noise: Noise = field(default_factory=Noise)
    disturbance: Disturbance = field(default_factory=Disturbance)
    initial: Initial = field(default_factory=Initial)
    metrics: Metrics = field(default_factory=Metrics)
    record: Record = field(default_factory=Record)
    estimator_gains: tuple = field(default_factory=_default_estimator_gains)
    """``((name, section), ...)``: the section of each estimator with a section of its own
    (:func:`jaxftc.estimators.own_sections`), read as ``scenario.<name>``."""

    def __getattr__(self, name: str):
        # Only called when normal lookup fails: an estimator's own section (scenario.eso).
        for key, section in self.__dict__.get("estimator_gains", ()):
            if key == name:
                return section
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def sections(self) -> dict[str, Any]:
        """Every section by name, in file order (the estimators' own sections after
        ``[filter]``)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "estimator_gains":
                continue
            out[f.name] = getattr(self, f.name)
            if f.name == "filter":
                out.update(self.estimator_gains)
        return out

    @classmethod
    def from_sections(cls, sections: Mapping[str, Any]) -> Scenario:
        """The scenario of ``{name: section}`` (every section, as :meth:`sections` gives)."""
        own = set(_estimators.own_sections())
        fixed = {k: v for k, v in sections.items() if k not in own}
        gains = tuple((k, v) for k, v in sections.items() if k in own)
        return cls(**fixed, estimator_gains=gains)

    @property
    def plant_model(self) -> _plants.Plant:
        """The :class:`~jaxftc.plants.Plant` named by ``[plant] kind``."""
        return _plants.get(self.plant.kind)

    # -- derived values -------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return int(round(self.simulation.duration / self.simulation.sample_time))

    @property
    def window(self) -> tuple[float, float]:
        """The metrics window ``(start, stop)``, s, the follow rules resolved
        (:mod:`jaxftc.names`)."""
        from . import names

        return names.value(self, "metrics.window_start"), names.value(self, "metrics.window_stop")

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Scenario:
        """Validated scenario from nested ``{section: {key: value}}``; missing keys take the
        defaults of the plant named by ``plant.kind`` (default :data:`DEFAULT_PLANT`)."""
        if not isinstance(data, Mapping):
            raise ScenarioError(f"scenario must be a table of sections, got {type(data).__name__}")
        plant = _plant_of(data)
        sections = _default_sections(plant)
        n = plant.n_states
        for name, values in data.items():
            if name not in sections:
                raise ScenarioError(
                    f"unknown section [{printable(name)}] (allowed: {', '.join(sections)})"
                )
            sections[name] = section_from(sections[name], name, values, n)
        scenario = cls.from_sections(sections)
        _check_consistency(scenario)
        return scenario

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain dict (JSON- and TOML-ready; ``None`` marks 'follow the default')."""
        return {
            name: {
                k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(section).items()
            }
            for name, section in self.sections().items()
        }

    def with_overrides(self, overrides: Iterable[str] | Mapping[str, Any]) -> Scenario:
        """New validated scenario with ``section.key=value`` overrides (TOML values)."""
        data = self.to_dict()
        items = list(
            overrides.items() if isinstance(overrides, Mapping) else map(parse_override, overrides)
        )
        kinds = [v for k, v in items if k == "plant.kind"]
        if kinds and kinds[-1] != self.plant.kind:
            # Another plant: its own keys and per-state lists, so start from its defaults.
            data = default(_plant_of({"plant": {"kind": kinds[-1]}})).to_dict()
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

    def inactive_keys(self) -> dict[str, str]:
        """Keys whose value has no effect in this scenario, with the reason (``to_toml``
        marks them): the LQR weights when ``controller.gain`` is set, a record the loop does not
        follow."""
        out = {}
        if self.controller.gain is not None:
            for key in ("state_weight", "input_weight"):
                out[f"controller.{key}"] = "controller.gain is set, no LQR design uses it"
        follows = "recorded" in (self.reference.kind, self.controller.input)
        if self.record.file is not None and not follows:
            out["record.file"] = "the loop follows it with reference.kind = 'recorded'"
        return out

    def to_toml(self, comments: bool = True) -> str:
        """The scenario as TOML that :func:`load` reads back to an equal scenario."""
        lines = []
        inactive = self.inactive_keys()
        for name, section in self.sections().items():
            lines.append(f"[{name}]")
            for sf in dataclasses.fields(section):
                value = getattr(section, sf.name)
                doc = sf.metadata.get("doc", "")
                if f"{name}.{sf.name}" in inactive:
                    doc = f"INACTIVE: {inactive[f'{name}.{sf.name}']}; {doc}"
                note = f"  # {doc}" if comments and doc else ""
                if value is None:
                    lines.append(f"# {sf.name} = ...{note}")
                else:
                    lines.append(f"{sf.name} = {toml_value(value)}{note}")
            lines.append("")
        return "\n".join(lines)


def _plant_of(data: Mapping[str, Any]) -> _plants.Plant:
    table = data.get("plant", {})
    kind = table.get("kind", DEFAULT_PLANT) if isinstance(table, Mapping) else DEFAULT_PLANT
    if not isinstance(kind, str):
        raise ScenarioError(f"plant.kind = {kind!r}: must be one of {', '.join(_plants.names())}")
    try:
        return _plants.get(kind)
    except KeyError:
        raise ScenarioError(
            f"plant.kind = {kind!r}: must be one of {', '.join(_plants.names())}"
        ) from None


_PER_STATE = {
    ("simulation", "state_limit"): math.inf,
    ("controller", "state_weight"): 1.0,
    ("noise", "state_std"): 0.0,
    ("initial", "state"): 0.0,
}


def _default_sections(plant: _plants.Plant) -> dict[str, Any]:
    """Every section of ``plant``'s default scenario, validated."""
    sections = Scenario().sections()
    plant_cls, nominal_cls = plant_sections(plant)
    sections["plant"], sections["nominal"] = plant_cls(), nominal_cls()
    n = plant.n_states
    for (name, key), fill in _PER_STATE.items():
        if len(getattr(sections[name], key)) != n:
            sections[name] = dataclasses.replace(sections[name], **{key: (fill,) * n})
    for name, values in plant.scenario_defaults().items():
        sections[name] = section_from(sections[name], name, values, n)
    return sections


def default(plant: str | _plants.Plant = DEFAULT_PLANT) -> Scenario:
    """The default scenario of ``plant`` (a name or a :class:`~jaxftc.plants.Plant`, which is
    registered): what ``jaxftc scenario --plant NAME`` prints.

    Raises:
        ScenarioError: for an unknown plant name, listing the valid ones.
    """
    if isinstance(plant, _plants.Plant):
        _plants.register(plant)
        plant = plant.name
    return Scenario.from_dict({"plant": {"kind": plant}})


def _split_key(dotted: str) -> tuple[str, str]:
    parts = dotted.split(".")
    if len(parts) != 2 or not all(parts):
        raise ScenarioError(f"override key {dotted!r} must be section.key, e.g. filter.bandwidth")
    return parts[0], parts[1]


def parse_override(text: str) -> tuple[str, Any]:
    """``'section.key=value'`` -> ``('section.key', value)``; the value is read as TOML, and
    as a bare string when it is not valid TOML (so ``friction.model=lugre`` works). A tool's
    section may have deeper keys (``montecarlo.plant.mass=...``)."""
    if "=" not in text:
        raise ScenarioError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        raise ScenarioError(f"override key {key!r} must be section.key, e.g. filter.bandwidth")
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


def _check_consistency(s: Scenario) -> None:
    sim = s.simulation
    if not sim.sample_time < sim.duration:
        raise ScenarioError(
            f"simulation.sample_time = {sim.sample_time!r}: must be below simulation.duration "
            f"= {sim.duration!r}"
        )
    ratio = sim.duration / sim.sample_time
    if not ratio < MAX_STEPS:
        raise ScenarioError(
            f"simulation.duration = {sim.duration!r}: {ratio:.4g} samples of sample_time = "
            f"{sim.sample_time!r}, more than a run can have ({MAX_STEPS - 1}: the per-sample "
            "noise is indexed by a 32-bit sample number); lower the duration or raise the "
            "sample time"
        )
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
    for key, uses in (
        ("reference.kind", s.reference.kind == "recorded"),
        ("controller.input", s.controller.input == "recorded"),
    ):
        if uses and s.record.file is None:
            raise ScenarioError(
                f"{key} = 'recorded': needs record.file (the recorded run to follow)"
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
        except IsADirectoryError:
            raise ScenarioError(f"--config {str(p)!r}: is a directory, not a file") from None
        except OSError as e:
            raise ScenarioError(f"--config {str(p)!r}: cannot be read ({e.strerror})") from None
        except UnicodeDecodeError:
            raise ScenarioError(f"--config {str(p)!r}: not a UTF-8 text file") from None
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(f"--config {str(p)!r}: not valid TOML ({e})") from None
    record = data.get("record")
    if path is not None and isinstance(record, dict) and isinstance(record.get("file"), str):
        # A record named in a scenario file is found beside that file.
        record["file"] = str(Path(path).parent / Path(record["file"]).expanduser())
    extra_names = tuple(extra_sections)
    extras = {k: dict(data.pop(k)) for k in list(data) if k in extra_names}
    scenario = Scenario.from_dict(data)
    own = []
    for text in overrides:
        key, value = parse_override(text)
        section, name = key.split(".", 1)
        if section in extra_names:
            extras.setdefault(section, {})[name] = value
        else:
            _split_key(key)
            own.append((key, value))
    if own:
        scenario = scenario.with_overrides(dict(own))
    return scenario, extras
