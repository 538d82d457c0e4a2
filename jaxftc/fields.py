"""One validator for every configuration field of jaxftc and the tools built on it.

A field is declared with :func:`spec` (a ``dataclasses.field`` whose metadata says its type and
rule) and checked with :func:`coerce`; every bad value raises :class:`ScenarioError` with one
line naming the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

STATES = "states"
"""``length`` of a per-state list: as many entries as the plant has states."""


class ScenarioError(ValueError):
    """A configuration value is invalid; the message names the field, the value and the rule."""


def spec(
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
    """A dataclass field with its validation rule in the metadata.

    Args:
        default: the default value (``None`` with ``optional``: "follow another value").
        kind: ``float``, ``int``, ``bool``, ``str`` or ``tuple`` (a list of floats).
        low, high, low_open: bounds (``low_open``: ``> low``).
        choices: allowed strings, or a function returning them (read at validation: a
            registry that grows).
        length: a tuple's length (an int, or :data:`STATES`).
        optional: ``None`` is allowed.
        allow_inf: ``+-inf`` is allowed (a float within the bounds).
        doc: one line, with the unit.
    """
    return dataclasses.field(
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


def positive(default, doc, **kw):
    return spec(default, float, low=0.0, low_open=True, doc=doc, **kw)


def nonnegative(default, doc, **kw):
    return spec(default, float, low=0.0, doc=doc, **kw)


def describe(meta) -> str:
    """The rule of a field, in words."""
    if meta["kind"] is bool:
        return "true or false"
    if meta["choices"]:
        return "one of " + ", ".join(choices(meta))
    parts = []
    if meta["low"] is not None:
        parts.append(("> " if meta["low_open"] else ">= ") + _bound(meta["low"]))
    if meta["high"] is not None:
        parts.append(f"<= {_bound(meta['high'])}")
    rule = " and ".join(parts) if parts else "finite"
    if meta["allow_inf"]:
        rule += " (inf allowed)"
    return rule


def choices(meta) -> tuple[str, ...]:
    """The allowed strings of a field (its ``choices``, called when it is a function)."""
    c = meta["choices"]
    return tuple(c() if callable(c) else c)


def printable(text) -> str:
    """``str(text)`` with its control characters escaped as in a ``repr`` (a message stays
    one line whatever the keys it names)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def _show(value) -> str:
    """``repr(value)`` for messages: an integer of over 30 digits shortened, ``12...(401
    digits)``, any other text cut at 200 characters."""
    text = repr(value)
    if isinstance(value, int) and len(text) > 30:
        return f"{text[:12]}...({len(text.lstrip('-'))} digits)"
    return text if len(text) <= 200 else text[:200] + "..."


def _bound(v) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


INT64 = (-(2**63), 2**63 - 1)
"""The range of every integer field (what JAX and NumPy can hold: seeds, counts)."""


def number(path: str, value: Any, meta, integer: bool = False):
    """A number checked against ``meta``'s bounds (an int when ``integer``, within
    :data:`INT64`)."""
    what = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{path} = {_show(value)}: must be {what} ({describe(meta)})")
    given = _show(value)
    if integer:
        if isinstance(value, float):
            if not value.is_integer():
                raise ScenarioError(f"{path} = {given}: must be an integer ({describe(meta)})")
            value = int(value)
        if not INT64[0] <= value <= INT64[1]:
            raise ScenarioError(
                f"{path} = {given}: must be a 64-bit integer ({describe(meta)}, <= {INT64[1]})"
            )
    else:
        if isinstance(value, int) and abs(value) >= 2**1024:  # float(value) would overflow
            raise ScenarioError(f"{path} = {given}: must be finite ({describe(meta)})")
        value = float(value)
        if math.isnan(value) or (math.isinf(value) and not meta["allow_inf"]):
            raise ScenarioError(f"{path} = {value!r}: must be finite ({describe(meta)})")
    low, high = meta["low"], meta["high"]
    rule = ("an integer " if integer else "") + describe(meta)
    if low is not None and (value < low or (meta["low_open"] and value == low)):
        raise ScenarioError(f"{path} = {value!r}: must be {rule}")
    if high is not None and value > high:
        raise ScenarioError(f"{path} = {value!r}: must be {rule}")
    return value


def coerce(path: str, value: Any, meta, n_states: int | None = None):
    """``value`` validated against a field's metadata (see :func:`spec`) and normalised
    (ints to floats where floats are asked for, lists to tuples).

    Args:
        path: the field's name in messages (``section.key``).
        n_states: the plant's number of states, for :data:`STATES` lengths.
    """
    kind = meta["kind"]
    if value is None:
        if meta["optional"]:
            return None
        raise ScenarioError(f"{path} = None: a value is required ({describe(meta)})")
    if kind is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{path} = {value!r}: must be true or false")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{path} = {value!r}: must be a string, {describe(meta)}")
        if meta["choices"] and value not in choices(meta):
            raise ScenarioError(f"{path} = {value!r}: must be {describe(meta)}")
        return value
    if kind is tuple:
        n = n_states if meta["length"] == STATES else meta["length"]
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ScenarioError(
                f"{path} = {value!r}: must be a list of {n} numbers ({describe(meta)})"
            )
        return tuple(number(f"{path}[{i}]", v, meta) for i, v in enumerate(value))
    return number(path, value, meta, kind is int)


def section_from(default_section, name: str, values: Mapping[str, Any], n_states=None):
    """A copy of the dataclass ``default_section`` with ``values`` validated and applied.

    Raises:
        ScenarioError: for an unknown key (listing the allowed ones) or a bad value.
    """
    if not isinstance(values, Mapping):
        raise ScenarioError(f"[{name}] must be a table of key = value, got {values!r}")
    fields = {f.name: f for f in dataclasses.fields(default_section)}
    updates = {}
    for key, value in values.items():
        if key not in fields:
            raise ScenarioError(
                f"unknown key '{printable(f'{name}.{key}')}' (allowed in [{name}]: "
                f"{', '.join(fields)})"
            )
        updates[key] = coerce(f"{name}.{key}", value, fields[key].metadata, n_states)
    return dataclasses.replace(default_section, **updates)


def integer(table: Mapping[str, Any], key: str, default: int, low: int, prefix: str) -> int:
    """``table[key]`` (or ``default``) as an integer ``>= low``; errors name ``prefix.key``."""
    meta = spec(default, int, low=low).metadata
    return number(f"{prefix}.{key}", table.get(key, default), meta, integer=True)


def names(value: Any, field: str, allowed) -> tuple[str, ...]:
    """A non-empty list of distinct names out of ``allowed`` (a list, or a comma-separated
    string as a command-line option gives it); errors name ``field``."""
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not value:
        raise ScenarioError(
            f"{field} = {value!r}: must be a non-empty list of {', '.join(allowed)}"
        )
    for v in value:
        if v not in allowed:
            raise ScenarioError(f"{field}: {v!r} is not one of {', '.join(allowed)}")
        if list(value).count(v) > 1:
            raise ScenarioError(f"{field} = {list(value)!r}: {v!r} appears twice")
    return tuple(value)
