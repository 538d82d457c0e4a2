"""jaxftc.records: recorded runs read back exactly, the EMPS layout, and every bad record refused
with one line naming the column and the sample."""

import tempfile
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxftc.fields import ScenarioError
from jaxftc.records import FORMATS, RecordError, from_arrays, load, save

GTAU, KP, KV = 35.15, 160.18, 243.45  # the published EMPS drive gain and cascade gains


def _write_csv(path: Path, header: str, rows) -> Path:
    path.write_text(header + "\n" + "".join(",".join(map(str, row)) + "\n" for row in rows))
    return path


def _run(n=40, dt=1e-3, seed=0):
    """A closed-loop run sampled at dt: time, output, input, reference."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    return t, rng.normal(size=n), 100.0 * rng.normal(size=n), np.sin(2 * np.pi * t)


def _refused(match_all, call):
    """``call`` raises a one-line RecordError (a ScenarioError) whose text after the
    ``record 'file':`` prefix contains every string (the file's name cannot match them)."""
    with pytest.raises(RecordError) as info:
        call()
    message = str(info.value)
    assert isinstance(info.value, ScenarioError)
    assert "\n" not in message, message
    assert message.startswith("record"), message
    body = message.split("': ", 1)[1] if message.startswith("record '") else message
    for part in match_all:
        assert part in body, f"{part!r} not in {body!r}"
    return message


# -- round trips ---------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_save_then_load_gives_the_arrays_back_exactly(tmp_path, suffix):
    t, y, u, r = _run()
    record = from_arrays(t, y, u, r, meta={"gtau": GTAU})
    path = tmp_path / f"run{suffix}"
    save(record, path)
    back = load(path)
    for name in ("time", "output", "input", "reference"):
        assert np.array_equal(getattr(back, name), getattr(record, name)), name
    assert np.array_equal(back.time, t)  # already k * dt: kept bit for bit
    assert back.columns == {"time": "t", "output": "y", "input": "u", "reference": "r"}
    assert back.source == str(path) and record.source == ""
    assert back.meta == ({"gtau": GTAU} if suffix == ".npz" else {})
    assert back.closed_loop and back.n == 40 and back.sample_time == 1e-3


def test_the_csv_header_is_t_y_u_r_and_a_column_not_recorded_is_left_out(tmp_path):
    t, y, _, _ = _run(n=5)
    save(from_arrays(t, y), tmp_path / "open.csv")
    lines = (tmp_path / "open.csv").read_text().splitlines()
    assert lines[0] == "t,y" and len(lines) == 6
    assert [float(v) for v in lines[3].split(",")] == [t[2], y[2]]
    back = load(tmp_path / "open.csv")
    assert back.input is None and back.reference is None and not back.closed_loop
    assert back.columns == {"time": "t", "output": "y"}


def test_custom_csv_columns_and_the_input_gain(tmp_path):
    rows = [(0.5 + 0.01 * k, 0.1 * k, 2.0 - k, -0.3 * k, "label") for k in range(6)]
    path = _write_csv(tmp_path / "drive.csv", " time_s , qm,vir,qg,note", rows)
    record = load(path, time="time_s", output="qm", input="vir", reference="qg", input_gain=GTAU)
    expected = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(1, 2, 3))
    assert np.array_equal(record.output, expected[:, 0])
    assert np.array_equal(record.input, GTAU * expected[:, 1])
    assert np.array_equal(record.reference, expected[:, 2])
    assert record.columns == {"time": "time_s", "output": "qm", "input": "vir", "reference": "qg"}
    assert record.time[0] == 0.0 and record.sample_time == pytest.approx(0.01, rel=1e-12)
    assert record.duration == pytest.approx(0.06, rel=1e-12)


def test_optional_columns_follow_their_names(tmp_path):
    t, y, u, r = _run(n=8)
    np.savez(tmp_path / "a.npz", time=t, pos=y, u=u, r=r, kp=KP, label=np.array("x"))
    assert load(tmp_path / "a.npz", time="time", output="pos").closed_loop
    record = load(tmp_path / "a.npz", time="time", output="pos", input=None, reference=None)
    assert record.input is None and record.reference is None
    assert record.meta == {"kp": KP}  # the 0-d numeric arrays beside the data
    np.savez(tmp_path / "b.npz", t=t, y=y)
    assert load(tmp_path / "b.npz").input is None  # the default name, absent: not recorded
    _refused(
        ["no array input 'force'", "arrays present: t, y"],
        lambda: load(tmp_path / "b.npz", input="force"),
    )


def test_a_window_keeps_start_le_t_minus_t0_lt_stop_and_starts_at_zero(tmp_path):
    t = 7.0 + 0.25 * np.arange(20)  # exact binary steps: the window's edges are unambiguous
    y = np.arange(20.0)
    np.savez(tmp_path / "w.npz", t=t, y=y)
    record = load(tmp_path / "w.npz", start=1.0, stop=2.0)
    assert np.array_equal(record.output, [4.0, 5.0, 6.0, 7.0])  # t - t0 = 1, 1.25, 1.5, 1.75
    assert np.array_equal(record.time, [0.0, 0.25, 0.5, 0.75])
    assert record.duration == 1.0
    assert np.array_equal(load(tmp_path / "w.npz", start=4.0).output, y[16:])
    # a gap outside the window does not matter; inside it, it is refused
    np.savez(tmp_path / "gap.npz", t=np.delete(t, 12), y=np.delete(y, 12))
    assert load(tmp_path / "gap.npz", stop=2.9).n == 12
    _refused(["time 't'", "sample 12"], lambda: load(tmp_path / "gap.npz"))
    # so is a NaN: named by its sample in the file
    np.savez(tmp_path / "nan.npz", t=t, y=np.where(np.arange(20) == 9, np.nan, y))
    assert load(tmp_path / "nan.npz", stop=2.0).n == 8
    _refused(["output 'y' sample 9 is nan"], lambda: load(tmp_path / "nan.npz", start=1.0))


def test_the_time_is_re_based_to_k_dt():
    t = 1234.5 + 0.002 * np.arange(50)
    record = from_arrays(t, np.zeros(50))
    assert record.time[0] == 0.0
    assert np.array_equal(record.time, np.arange(50) * record.sample_time)
    assert record.sample_time == pytest.approx(0.002, rel=1e-9)
    again = from_arrays(record.time, record.output)
    assert np.array_equal(again.time, record.time)


def test_a_record_is_read_only():
    record = from_arrays(*_run(n=4))
    with pytest.raises(ValueError):
        record.output[0] = 1.0


# -- EMPS ----------------------------------------------------------------------------------------


def _emps(path: Path, n=300, column=True, **changes) -> dict:
    """A file in the published EMPS layout: (N,1) columns (or (1,N)), 1x1 scalars."""
    rng = np.random.default_rng(1)
    t = np.arange(n) * 1e-3
    qg = 0.1 * np.sin(2 * np.pi * t / 5)
    data = dict(
        t=t,
        qm=qg + 1e-5 * rng.normal(size=n),
        qg=qg,
        vir=rng.uniform(-10, 10, size=n),
        gtau=GTAU,
        kp=KP,
        kv=KV,
    )
    data.update(changes)
    data = {k: v for k, v in data.items() if v is not None}
    shaped = {
        k: (np.reshape(v, (-1, 1) if column else (1, -1)) if np.ndim(v) else np.array([[v]]))
        for k, v in data.items()
    }
    scipy.io.savemat(path, shaped)
    return data


@pytest.mark.parametrize("column", [True, False], ids=["Nx1", "1xN"])
def test_emps_layout(tmp_path, column):
    data = _emps(tmp_path / "DATA_EMPS.mat", column=column)
    assert scipy.io.loadmat(tmp_path / "DATA_EMPS.mat")["qm"].shape == (
        (300, 1) if column else (1, 300)
    )
    record = load(tmp_path / "DATA_EMPS.mat")
    assert np.array_equal(record.output, data["qm"])
    assert np.array_equal(record.reference, data["qg"])
    assert np.array_equal(record.input, GTAU * data["vir"])  # the motor force, N
    assert np.array_equal(record.time, data["t"]) and record.sample_time == 1e-3
    assert record.meta == {"gtau": GTAU, "kp": KP, "kv": KV}
    assert record.columns == {"time": "t", "output": "qm", "reference": "qg", "input": "vir"}
    assert record.closed_loop and record.duration == pytest.approx(0.3)


def test_emps_by_name_with_a_window(tmp_path):
    data = _emps(tmp_path / "pulses.bin")
    record = load(tmp_path / "pulses.bin", format="emps", start=0.1, stop=0.2)
    assert record.n == 100 and record.time[0] == 0.0
    assert np.array_equal(record.output, data["qm"][100:200])


def test_emps_refuses_what_does_not_apply(tmp_path):
    path = tmp_path / "DATA_EMPS.mat"
    _emps(path)
    _refused(["EMPS layout is fixed", "output='pos'"], lambda: load(path, output="pos"))
    _refused(["input_gain = 2.0", "gtau"], lambda: load(path, input_gain=2.0))
    _emps(path, vir=None)
    _refused(["'vir'", "gtau, kp, kv, qg, qm, t"], lambda: load(path))
    _emps(path, gtau=np.array([1.0, 2.0]))
    _refused(["'gtau'", "must be a number"], lambda: load(path))


def test_emps_names_the_variable_and_sample_of_a_nan(tmp_path):
    qm = np.zeros(300)
    qm[17] = np.nan
    _emps(tmp_path / "run.mat", qm=qm)
    message = _refused(["output 'qm'", "sample 17", "nan"], lambda: load(tmp_path / "run.mat"))
    assert message.startswith(f"record {str(tmp_path / 'run.mat')!r}:")


# -- bad records ---------------------------------------------------------------------------------

HEADER = "t,qm,u"
GOOD = [(k * 0.01, 0.1 * k, 1.0) for k in range(30)]


def _with(k, row):
    rows = list(GOOD)
    rows[k] = row
    return rows


CSV_CASES = {
    # name: (rows, load arguments, what the message must name)
    "nan": (_with(17, (0.17, "nan", 1.0)), {}, ["column output 'qm'", "sample 17 is nan"]),
    "inf": (_with(3, (0.03, 0.3, "-inf")), {}, ["column input 'u'", "sample 3 is -inf"]),
    "not a number": (
        _with(4, (0.04, "abc", 1.0)),
        {},
        ["output 'qm'", "sample 4", "line 6", "'abc'"],
    ),
    "empty cell": (_with(9, (0.09, "", 1.0)), {}, ["output 'qm'", "sample 9", "not a number"]),
    "ragged": (_with(5, (0.05, 0.5)), {}, ["line 7", "sample 5", "2 cells", "header 3"]),
    "repeated time": (
        _with(5, (0.04, 0.5, 1.0)),
        {},
        ["time 't'", "sample 5", "strictly increasing"],
    ),
    "not uniform": (_with(8, (0.085, 0.8, 1.0)), {}, ["time 't'", "sample 8", "median step 0.01"]),
    "time nan": (_with(2, ("nan", 0.2, 1.0)), {}, ["time 't'", "sample 2 is nan"]),
    "two samples": (GOOD[:2], {}, ["2 samples", "at least 3"]),
    "no rows": ([], {}, ["empty"]),
    "missing output": (GOOD, {"output": "y"}, ["no column output 'y'", "t, qm, u"]),
    "missing named input": (GOOD, {"input": "vir"}, ["input 'vir'", "t, qm, u"]),
    "start after stop": (GOOD, {"start": 0.2, "stop": 0.1}, ["start = 0.2", "stop = 0.1"]),
    "negative start": (GOOD, {"start": -1.0}, ["start = -1.0"]),
    "window too short": (GOOD, {"start": 0.1, "stop": 0.12}, ["keeps 2 of 30", "at least 3"]),
    "window past the end": (GOOD, {"start": 5.0}, ["keeps 0 of 30"]),
    "bad format": (GOOD, {"format": "xlsx"}, ["'xlsx'", ", ".join(FORMATS)]),
    "gain not finite": (GOOD, {"input_gain": float("inf")}, ["input_gain = inf"]),
    "no time": (GOOD, {"time": None}, ["time column is required"]),
}


@pytest.mark.parametrize("case", CSV_CASES)
def test_bad_csv_records_are_refused(tmp_path, case):
    rows, kwargs, parts = CSV_CASES[case]
    path = _write_csv(tmp_path / "run.csv", HEADER, rows)
    kwargs = {"output": "qm", **kwargs}
    message = _refused(parts, lambda: load(path, **kwargs))
    assert message.startswith(f"record {str(path)!r}: ")


def test_bad_files_are_refused(tmp_path):
    message = _refused(["file not found"], lambda: load(tmp_path / "nope.csv"))
    assert message == f"record {str(tmp_path / 'nope.csv')!r}: file not found"
    (tmp_path / "d.csv").mkdir()
    _refused(["is a directory"], lambda: load(tmp_path / "d.csv"))
    for suffix in (".csv", ".npz", ".mat"):
        (tmp_path / f"zero{suffix}").write_bytes(b"")
        _refused(["is empty (0 bytes)"], lambda s=suffix: load(tmp_path / f"zero{s}"))
    (tmp_path / "junk.npz").write_bytes(b"not a zip archive")
    _refused(["not an NPZ archive"], lambda: load(tmp_path / "junk.npz"))
    (tmp_path / "junk.mat").write_bytes(b"not a MATLAB file at all")
    _refused(["not a MATLAB .mat file"], lambda: load(tmp_path / "junk.mat"))
    (tmp_path / "latin.csv").write_bytes("t,y\n0,\xe9\n".encode("latin-1"))
    _refused(["not a UTF-8 text file"], lambda: load(tmp_path / "latin.csv"))
    _refused(["suffix '.txt'", "csv, npz, emps"], lambda: load(tmp_path / "run.txt"))
    _write_csv(tmp_path / "twice.csv", "t,y,y", GOOD)
    _refused(["output 'y'", "2 times"], lambda: load(tmp_path / "twice.csv"))


def test_bad_npz_arrays_are_refused(tmp_path):
    t = np.arange(10) * 0.1
    cases = {
        "short": (dict(t=t, y=np.zeros(9)), ["output 'y' has 9 samples", "time 't' has 10"]),
        "matrix": (dict(t=t, y=np.zeros((10, 2))), ["output 'y'", "shape (10, 2)"]),
        "text": (dict(t=t, y=np.array(["a"] * 10)), ["output 'y'", "not numeric"]),
        "scalar": (dict(t=t, y=np.float64(1.0)), ["output 'y'", "scalar"]),
        "no samples": (dict(t=np.zeros(0), y=np.zeros(0)), ["time 't'", "empty"]),
        "reference inf": (
            dict(t=t, y=t, r=np.where(t > 0.55, np.inf, 0)),
            ["reference 'r'", "sample 6 is inf"],
        ),
    }
    for name, (arrays, parts) in cases.items():
        np.savez(tmp_path / f"{name}.npz", **arrays)
        _refused(parts, lambda n=name: load(tmp_path / f"{n}.npz"))
    np.savez(tmp_path / "pickled.npz", t=t, y=np.array([None] * 10, dtype=object))
    _refused(
        ["array output 'y' cannot be read", "allow_pickle"], lambda: load(tmp_path / "pickled.npz")
    )
    np.save(tmp_path / "single.npy", t)
    _refused(["single .npy array"], lambda: load(tmp_path / "single.npy", format="npz"))
    np.savez(tmp_path / "open.npz", t=t, y=t)
    _refused(["input_gain = 2.0", "no input"], lambda: load(tmp_path / "open.npz", input_gain=2.0))


def test_from_arrays_and_save_refuse_too(tmp_path):
    t, y, u, _ = _run(n=10)
    _refused(["record: column input 'u' has 9 samples"], lambda: from_arrays(t, y, u[:9]))
    message = _refused(
        ["column output 'y' sample 4 is nan"],
        lambda: from_arrays(t, np.where(t > 0.0035, np.nan, y), source="bench"),
    )
    assert message.startswith("record 'bench': ")
    _refused(["output column is required"], lambda: from_arrays(t, None))
    _refused(["meta 'kp'"], lambda: from_arrays(t, y, meta={"kp": "fast"}))
    _refused(["cannot be written"], lambda: save(from_arrays(t, y), tmp_path / "no" / "run.csv"))
    _refused(["'.txt'", ".csv or .npz"], lambda: save(from_arrays(t, y), tmp_path / "run.txt"))
    _refused(
        ["meta 'u'", "name of a column"],
        lambda: save(from_arrays(t, y, u, meta={"u": 1.0}), tmp_path / "run.npz"),
    )


# -- properties ----------------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@st.composite
def runs(draw):
    n = draw(st.integers(3, 40))
    dt = draw(st.floats(1e-4, 10.0))
    t0 = draw(st.floats(-1e3, 1e3))
    column = st.lists(finite, min_size=n, max_size=n).map(np.array)
    optional = st.none() | column
    return t0 + dt * np.arange(n), dt, draw(column), draw(optional), draw(optional)


@settings(max_examples=60, deadline=None)
@given(runs())
def test_any_uniform_finite_record_round_trips(run):
    t, dt, y, u, r = run
    record = from_arrays(t, y, u, r)
    assert record.time[0] == 0.0 and record.n == len(t)
    assert record.sample_time == pytest.approx(dt, rel=1e-6)
    assert np.array_equal(record.output, y)
    with tempfile.TemporaryDirectory() as folder:
        for suffix in (".csv", ".npz"):
            save(record, Path(folder) / f"run{suffix}")
            back = load(Path(folder) / f"run{suffix}")
            for name in ("time", "output", "input", "reference"):
                a, b = getattr(record, name), getattr(back, name)
                assert (a is None and b is None) or np.array_equal(a, b), (suffix, name)


@settings(max_examples=60, deadline=None)
@given(runs(), st.data())
def test_a_nonfinite_sample_is_named_wherever_it_is(run, data):
    t, _, y, u, _ = run
    arrays = {"output": y.copy(), "input": (y if u is None else u).copy()}
    role = data.draw(st.sampled_from(sorted(arrays)))
    k = data.draw(st.integers(0, len(t) - 1))
    bad = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    arrays[role][k] = bad
    _refused(
        [f"column {role}", f"sample {k} is {bad!r}"],
        lambda: from_arrays(t, arrays["output"], arrays["input"]),
    )
