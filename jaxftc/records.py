"""Recorded runs: the measured time series a plant and its friction are identified from.

A record is one experiment sampled at a uniform step: the time, the measured tracked output
(a position), and where they were recorded the input applied to the plant (in the plant's unit,
N, any drive gain applied) and the reference the loop tracked. A record with a reference is a
closed-loop run. :func:`load` reads one from a file, :func:`from_arrays` builds one from arrays
with the same checks, :func:`save` writes one back.

Formats (``load(path, format=...)``; ``"auto"`` picks by suffix: ``.csv``, ``.npz``, ``.mat``):

- ``csv``: a header row of names, comma separated, then one sample per row. The role arguments
  name the columns (defaults ``t``, ``y``, ``u``, ``r``); only those columns are read.
- ``npz``: named arrays (``numpy.savez``), one per column, named as in CSV; 0-d numeric arrays
  beside them are the record's ``meta``.
- ``emps``: the MATLAB files of the EMPS benchmark (A. Janot, M. Gautier, M. Brunot, "Data set
  and reference models of EMPS", Nonlinear System Identification Benchmarks, 2019),
  ``DATA_EMPS.mat`` and ``DATA_EMPS_PULSES.mat``, read with ``scipy.io.loadmat``. Their layout
  is fixed: columns ``t`` (time, s), ``qm`` (measured motor position, m), ``qg`` (reference
  position, m), ``vir`` (the output of the velocity controller, the drive's input, V), and
  scalars ``gtau`` (the drive gain, N/V; 35.15 published), ``kp`` (position-loop gain, 1/s) and
  ``kv`` (velocity-loop gain, V/(m/s)) of the P-PI cascade. The record's output is ``qm``, its
  reference ``qg``, its input the motor force ``gtau * vir`` (N); ``meta`` holds ``gtau``,
  ``kp`` and ``kv``.

Time is re-based: after the window ``start <= t - t[0] < stop`` is cut, the record's time is
``k * dt`` for samples ``k = 0 .. n-1``, ``dt`` the median step of the window (or, where the
time is exactly ``k * dt`` already, that ``dt``: a saved record reads back bit for bit). The
time must be finite and strictly increasing over the whole file, and uniform (every step within
``1e-6 * dt`` of ``dt``) over the window; the other columns must be finite over the window.

Every unusable record raises :class:`RecordError` with one line naming the file, the column (its
role and name) and the first bad sample.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .fields import ScenarioError

FORMATS = ("auto", "csv", "npz", "emps")
"""The ``format`` names :func:`load` accepts."""

SUFFIXES = {".csv": "csv", ".npz": "npz", ".mat": "emps"}
"""The format ``"auto"`` picks for each file suffix."""

ROLES = ("time", "output", "input", "reference")
DEFAULT_COLUMNS = {"time": "t", "output": "y", "input": "u", "reference": "r"}
"""Role -> the column name :func:`load` looks for by default and :func:`save` writes."""

EMPS_COLUMNS = {"time": "t", "output": "qm", "reference": "qg", "input": "vir"}
EMPS_SCALARS = ("gtau", "kp", "kv")

MIN_SAMPLES = 3
UNIFORM_TOLERANCE = 1e-6
"""A step may differ from the median step by this fraction of it."""


class RecordError(ScenarioError):
    """A record cannot be used; one line naming the file, the column and the sample."""


@dataclass(frozen=True, eq=False)
class Record:
    """One recorded run, validated and re-based (its arrays are read-only).

    Compare two records array by array (``np.array_equal``): ``==`` is identity.
    """

    time: np.ndarray  # (N,) float64, s: k * sample_time, k = 0 .. N-1
    output: np.ndarray  # (N,) float64, the measured tracked output (position)
    input: np.ndarray | None  # (N,) float64, the applied input in the plant's unit (N)
    reference: np.ndarray | None  # (N,) float64, the reference of the tracked output
    source: str  # the file it came from ("" if built in memory)
    columns: dict[str, str]  # role -> column/variable name read: {"time": "t", ...}
    meta: dict[str, float]  # scalars found beside the data (EMPS: gtau, kp, kv), else {}

    @property
    def sample_time(self) -> float:
        """The uniform step, s."""
        return float(self.time[1] - self.time[0])

    @property
    def n(self) -> int:
        """The number of samples."""
        return int(self.time.shape[0])

    @property
    def duration(self) -> float:
        """``n * sample_time``, s: the horizon of a loop stepping samples ``0 .. n-1``."""
        return self.n * self.sample_time

    @property
    def closed_loop(self) -> bool:
        """Whether the record has the reference its loop tracked."""
        return self.reference is not None


def load(
    path,
    *,
    format="auto",
    time="t",
    output="y",
    input="u",
    reference="r",
    input_gain=1.0,
    start=0.0,
    stop=None,
) -> Record:
    """Read a record from a file.

    Args:
        path: a ``.csv``, ``.npz`` or ``.mat`` (EMPS) file.
        format: one of :data:`FORMATS`; ``"auto"`` picks by suffix (:data:`SUFFIXES`).
        time, output: the column (CSV) or array (NPZ) names of the time (s) and of the measured
            tracked output; both required.
        input, reference: the names of the applied input and of the reference, or ``None``
            (not recorded). A default name (``u``, ``r``) that the file lacks is not recorded;
            a name given otherwise must be there.
        input_gain: multiplies the input column into the plant's unit (e.g. a drive gain, N/V).
            EMPS: must be 1 (the gain is the file's ``gtau``).
        start, stop: the window kept, s from the file's first sample: ``start <= t - t[0] <
            stop`` (``stop=None``: to the end). The record's time starts at 0 there.

    Returns:
        The :class:`Record`; its ``columns`` name what was read for each role.

    Raises:
        RecordError: the file cannot be read or its record cannot be used (one line).
    """
    source = str(path)
    path = Path(path)
    where = _where(source)
    if format not in FORMATS:
        raise RecordError(f"{where}: format {format!r} must be one of {', '.join(FORMATS)}")
    if format == "auto":
        format = SUFFIXES.get(path.suffix.lower())
        if format is None:
            raise RecordError(
                f"{where}: cannot tell the format from the suffix {path.suffix!r} "
                f"(known: {', '.join(SUFFIXES)}); pass format= one of {', '.join(FORMATS[1:])}"
            )
    gain = _number(where, "input_gain", input_gain)
    if gain == 0.0:
        raise RecordError(f"{where}: input_gain = 0.0 must be finite and non-zero")
    start, stop = _window(where, start, stop)
    names = {"time": time, "output": output, "input": input, "reference": reference}
    if format == "emps":
        changed = [f"{role}={n!r}" for role, n in names.items() if n != DEFAULT_COLUMNS[role]]
        if changed:
            raise RecordError(
                f"{where}: the EMPS layout is fixed (t, qm, qg, vir); {', '.join(changed)} "
                "does not apply"
            )
        if gain != 1.0:
            raise RecordError(
                f"{where}: input_gain = {gain!r} does not apply to EMPS: its input is "
                "gtau * vir with gtau from the file"
            )
        arrays, meta = _read_emps(path, where)
        chosen, gain = dict(EMPS_COLUMNS), meta["gtau"]
    else:
        for role in ("time", "output"):
            if names[role] is None:
                raise RecordError(f"{where}: the {role} column is required (got {role}=None)")
        reader = _read_csv if format == "csv" else _read_npz
        arrays, meta, chosen = reader(path, where, names)
        if "input" not in chosen and gain != 1.0:
            raise RecordError(
                f"{where}: input_gain = {gain!r} given but the record has no input column"
            )
    return _record(where, source, chosen, arrays, meta, gain, start, stop)


def from_arrays(time, output, input=None, reference=None, *, source="", meta=None) -> Record:
    """A validated record from arrays (the same checks as :func:`load`; time re-based).

    Args:
        time: (N,) s, strictly increasing and uniform.
        output: (N,) the measured tracked output.
        input, reference: (N,) or ``None`` (not recorded).
        source: where the arrays came from, for messages (``""``: built in memory).
        meta: scalars to keep beside the data.

    Returns:
        The :class:`Record`, its ``columns`` the names :func:`save` writes (``t``, ``y``,
        ``u``, ``r``).
    """
    where = _where(source)
    given = {"time": time, "output": output, "input": input, "reference": reference}
    for role in ("time", "output"):
        if given[role] is None:
            raise RecordError(f"{where}: the {role} column is required (got {role}=None)")
    chosen = {role: DEFAULT_COLUMNS[role] for role, a in given.items() if a is not None}
    arrays = {role: given[role] for role in chosen}
    scalars = {str(k): _number(where, f"meta {k!r}", v) for k, v in (meta or {}).items()}
    return _record(where, str(source), chosen, arrays, scalars, 1.0, 0.0, math.inf)


def save(record: Record, path) -> None:
    """Write a record as CSV (``.csv``: header ``t,y,u,r``) or NPZ (``.npz``: arrays
    ``t, y, u, r`` and ``meta`` as 0-d arrays); a column not recorded is left out.

    ``load(path)`` with the default names reads it back exactly (CSV writes each value's
    ``repr``, which parses back to the same float64).
    """
    path = Path(path)
    where = _where(str(path))
    columns = {
        name: array
        for name, array in zip(
            DEFAULT_COLUMNS.values(),
            (record.time, record.output, record.input, record.reference),
            strict=True,
        )
        if array is not None
    }
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            values = [np.asarray(a, dtype=np.float64).tolist() for a in columns.values()]
            rows = zip(*values, strict=True)
            lines = [",".join(columns), *(",".join(map(repr, row)) for row in rows)]
            path.write_text("\n".join(lines) + "\n")
        elif suffix == ".npz":
            clash = sorted(set(record.meta) & set(columns))
            if clash:
                raise RecordError(f"{where}: meta {clash[0]!r} has the name of a column")
            scalars = {k: np.float64(v) for k, v in record.meta.items()}
            arrays = {k: np.asarray(a, dtype=np.float64) for k, a in columns.items()}
            np.savez(path, **arrays, **scalars)
        else:
            raise RecordError(f"{where}: save writes .csv or .npz, not {path.suffix!r}")
    except OSError as e:
        raise RecordError(f"{where}: cannot be written ({_reason(e)})") from None


# -- readers: each returns role -> raw array, the meta scalars, role -> name read ----------------


def _read_csv(path: Path, where: str, names: dict) -> tuple[dict, dict, dict]:
    text = _read_bytes(path, where)
    try:
        text = text.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise RecordError(f"{where}: not a UTF-8 text file") from None
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or not any(cell.strip() for cell in header):
        raise RecordError(f"{where}: is empty (no header row)")
    header = [cell.strip() for cell in header]
    chosen = _choose(where, "column", header, names)
    for role, name in chosen.items():
        if header.count(name) > 1:
            raise RecordError(
                f"{where}: column {role} {name!r} appears {header.count(name)} times in the header"
            )
    index = {role: header.index(name) for role, name in chosen.items()}
    values = {role: [] for role in chosen}
    sample = 0
    for row in reader:
        if not row:
            continue  # a blank line
        if len(row) != len(header):
            raise RecordError(
                f"{where}: line {reader.line_num} (sample {sample}) has {len(row)} cells, "
                f"the header {len(header)}"
            )
        for role, i in index.items():
            try:
                values[role].append(float(row[i]))
            except ValueError:
                raise RecordError(
                    f"{where}: column {role} {chosen[role]!r} sample {sample} (line "
                    f"{reader.line_num}) is {row[i]!r}, not a number"
                ) from None
        sample += 1
    if sample == 0:
        raise RecordError(f"{where}: is empty (a header and no rows)")
    arrays = {role: np.array(v, dtype=np.float64) for role, v in values.items()}
    return arrays, {}, chosen


def _read_npz(path: Path, where: str, names: dict) -> tuple[dict, dict, dict]:
    _read_bytes(path, where, probe=True)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise RecordError(f"{where}: not an NPZ archive ({_reason(e)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise RecordError(f"{where}: is a single .npy array, not an NPZ archive of named arrays")
    with archive:
        present = list(archive.files)
        if not present:
            raise RecordError(f"{where}: is empty (no arrays)")
        chosen = _choose(where, "array", present, names)
        arrays = {}
        for role, name in chosen.items():
            try:
                arrays[role] = archive[name]
            except (OSError, ValueError, EOFError) as e:
                raise RecordError(
                    f"{where}: array {role} {name!r} cannot be read ({_reason(e)})"
                ) from None
        meta = {}
        for name in present:
            if name in chosen.values():
                continue
            try:
                value = archive[name]
            except (OSError, ValueError, EOFError):
                continue  # not data of the record (e.g. a pickled object): left alone
            if value.ndim == 0 and value.dtype.kind in "biuf" and np.isfinite(value):
                meta[name] = float(value)
    return arrays, meta, chosen


def _read_emps(path: Path, where: str) -> tuple[dict, dict]:
    from scipy.io import loadmat  # scipy is imported only when a MATLAB file is read

    _read_bytes(path, where, probe=True)
    try:
        data = loadmat(path)
    except NotImplementedError:
        raise RecordError(
            f"{where}: is a MATLAB v7.3 (HDF5) file, which scipy.io.loadmat cannot read "
            "(save it with -v7)"
        ) from None
    except Exception as e:  # loadmat fails on a non-MATLAB file in many ways (IndexError, ...)
        raise RecordError(f"{where}: not a MATLAB .mat file ({_reason(e)})") from None
    present = sorted(k for k in data if not k.startswith("__"))
    for name in (*EMPS_COLUMNS.values(), *EMPS_SCALARS):
        if name not in data:
            raise RecordError(
                f"{where}: no EMPS variable {name!r} (variables present: "
                f"{', '.join(present) or 'none'})"
            )
    meta = {}
    for name in EMPS_SCALARS:
        value = np.asarray(data[name])
        if value.size != 1 or value.dtype.kind not in "biuf":
            raise RecordError(
                f"{where}: EMPS variable {name!r} must be a number, got shape {value.shape} "
                f"of {value.dtype}"
            )
        meta[name] = float(value.reshape(()))
        if not math.isfinite(meta[name]) or (name == "gtau" and meta[name] == 0.0):
            raise RecordError(f"{where}: EMPS variable {name!r} = {meta[name]!r} is not usable")
    arrays = {role: data[name] for role, name in EMPS_COLUMNS.items()}
    return arrays, meta


# -- the checks shared by every format -----------------------------------------------------------


def _record(where, source, chosen, arrays, meta, gain, start, stop) -> Record:
    """Validate the columns, cut the window, re-base the time (see the module docstring)."""
    label = {role: f"column {role} {name!r}" for role, name in chosen.items()}
    columns = {role: _column(where, label[role], arrays[role]) for role in chosen}
    t = columns["time"]
    n = t.shape[0]
    for role, a in columns.items():
        if a.shape[0] != n:
            raise RecordError(
                f"{where}: {label[role]} has {a.shape[0]} samples but {label['time']} has {n}"
            )
    if n < MIN_SAMPLES:
        raise RecordError(f"{where}: has {n} samples; a record needs at least {MIN_SAMPLES}")
    _finite(where, label["time"], t, 0)
    steps = np.diff(t)
    if np.any(steps <= 0.0):
        k = int(np.argmax(steps <= 0.0)) + 1
        raise RecordError(
            f"{where}: {label['time']} sample {k} is {float(t[k])!r}, not after sample {k - 1} "
            f"({float(t[k - 1])!r}): time must be strictly increasing"
        )
    relative = t - t[0]
    first, last = (int(i) for i in np.searchsorted(relative, [start, stop], side="left"))
    if last - first < MIN_SAMPLES:
        raise RecordError(
            f"{where}: the window start = {start!r} s, stop = {stop!r} s keeps {last - first} of "
            f"{n} samples (the record spans {float(relative[-1])!r} s); a record needs at least "
            f"{MIN_SAMPLES}"
        )
    columns = {role: a[first:last] for role, a in columns.items()}
    for role, a in columns.items():
        _finite(where, label[role], a, first)
    t = columns["time"]
    steps = np.diff(t)
    dt = float(np.median(steps))
    off = np.abs(steps - dt) > UNIFORM_TOLERANCE * dt
    if np.any(off):
        k = int(np.argmax(off))
        raise RecordError(
            f"{where}: {label['time']} sample {first + k + 1}: the step {float(steps[k])!r} s "
            f"differs from the median step {dt!r} s (time must be uniform to "
            f"{UNIFORM_TOLERANCE:g} of the step)"
        )
    relative = t - t[0]
    k = np.arange(t.shape[0])
    if np.array_equal(k * relative[1], relative):
        dt = float(relative[1])  # already k * dt: keep it bit for bit
    output = dict.fromkeys(ROLES)
    output.update(columns)
    output["time"] = k * dt
    if output["input"] is not None:
        output["input"] = gain * output["input"]
        _finite(where, f"{label['input']} times the gain {gain!r}", output["input"], first)
    for a in output.values():
        if a is not None:
            a.flags.writeable = False
    return Record(
        time=output["time"],
        output=output["output"],
        input=output["input"],
        reference=output["reference"],
        source=source,
        columns=dict(chosen),
        meta=dict(meta),
    )


def _choose(where: str, kind: str, present: list, names: dict) -> dict:
    """Role -> the name to read; a default-named optional column that is absent is skipped."""
    chosen = {}
    for role in ROLES:
        name = names[role]
        if name is None:
            continue
        if name in present:
            chosen[role] = name
        elif role in ("time", "output") or name != DEFAULT_COLUMNS[role]:
            raise RecordError(
                f"{where}: no {kind} {role} {name!r} ({kind}s present: {', '.join(present)})"
            )
    return chosen


def _column(where: str, label: str, raw) -> np.ndarray:
    a = np.asarray(raw)
    if a.dtype.kind not in "biuf":
        raise RecordError(f"{where}: {label} is not numeric (dtype {a.dtype})")
    if a.ndim == 0:
        raise RecordError(f"{where}: {label} is a scalar, not a column of samples")
    if a.ndim > 1:
        if sum(d > 1 for d in a.shape) > 1:
            raise RecordError(f"{where}: {label} has shape {a.shape}, not a single column")
        a = a.reshape(-1)  # MATLAB's (N, 1) or (1, N)
    if a.shape[0] == 0:
        raise RecordError(f"{where}: {label} is empty (no samples)")
    return np.array(a, dtype=np.float64)


def _finite(where: str, label: str, a: np.ndarray, offset: int) -> None:
    bad = ~np.isfinite(a)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise RecordError(
            f"{where}: {label} sample {offset + k} is {float(a[k])!r} (a record must be finite)"
        )


def _number(where: str, name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise RecordError(f"{where}: {name} = {value!r} is not a number") from None
    if not math.isfinite(x):
        raise RecordError(f"{where}: {name} = {x!r} must be finite")
    return x


def _window(where: str, start, stop) -> tuple[float, float]:
    start = _number(where, "start", start)
    stop = math.inf if stop is None else _number(where, "stop", stop)
    if start < 0.0:
        raise RecordError(f"{where}: start = {start!r} s must be >= 0 (s from the first sample)")
    if start >= stop:
        raise RecordError(f"{where}: start = {start!r} s must be before stop = {stop!r} s")
    return start, stop


def _read_bytes(path: Path, where: str, probe: bool = False) -> bytes:
    """The file's bytes (``probe``: only check that it can be opened, and is not empty)."""
    try:
        with path.open("rb") as f:
            data = f.read(1) if probe else f.read()
    except FileNotFoundError:
        raise RecordError(f"{where}: file not found") from None
    except IsADirectoryError:
        raise RecordError(f"{where}: is a directory, not a file") from None
    except OSError as e:
        raise RecordError(f"{where}: cannot be read ({_reason(e)})") from None
    if not data:
        raise RecordError(f"{where}: is empty (0 bytes)")
    return data


def _reason(e: Exception) -> str:
    """An exception's text on one line."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return " ".join(f"{type(e).__name__}: {e}".split())


def _where(source: str) -> str:
    return f"record {source!r}" if source else "record"


__all__ = ["FORMATS", "Record", "RecordError", "from_arrays", "load", "save"]
