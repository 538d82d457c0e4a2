"""Bad input is a :class:`~jaxftc.ScenarioError` (one line, exit 2), never another exception.

Property-based (``hypothesis``): random mutations of valid configurations (types, signs,
magnitudes, NaN/inf, huge integers, missing and extra keys, wrong list lengths, unknown
sections, other plants) either validate or raise ``ScenarioError``; then the command lines:
bad paths, runs too big for the memory and what a hostile user tried (tools' sections that
are not tables, empty paths, output files that are directories, multi-host options without
their coordinator, stdout on a full disk or a closed pipe) are one line on stderr and exit
code 2, before anything is compiled.
"""

import copy
import math
import subprocess
import sys
import tomllib
from importlib import import_module

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxftc
from jaxftc import ScenarioError
from jaxftc.cli.commandline import check_memory, input_file, output_directory
from montecarlo.config import from_tables
from tuning.config import TuningConfig

PLANTS = ("cart_pole", "two_mass", "linear_axis")

SPECIAL = [
    0,
    -1,
    1,
    0.0,
    -0.0,
    1e308,
    -1e308,
    1e-320,
    math.nan,
    math.inf,
    -math.inf,
    2**63,
    2**64,
    -(2**63) - 1,
    10**400,
    "",
    "nan",
    "inf",
    "garbage",
    [],
    {},
]


def weird(huge: bool = True):
    """Values of every type and magnitude, as TOML (and ``--set``) can give them; ``huge``:
    with integers too large for a float (TOML has no limit on integers)."""
    special = [v for v in SPECIAL if huge or not (isinstance(v, int) and abs(v) > 2**1023)]
    return st.one_of(
        st.sampled_from(special),
        st.none(),
        st.booleans(),
        st.integers(),
        st.integers(
            min_value=-(10**400) if huge else -(2**70), max_value=10**400 if huge else 2**70
        ),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=8),
        st.lists(st.one_of(st.floats(), st.integers(), st.sampled_from(special)), max_size=6),
        st.dictionaries(st.text(max_size=6), st.one_of(st.integers(), st.floats()), max_size=3),
    )


WEIRD = weird()


def _paths(node, prefix=()):
    """Every path into nested dicts and lists (keys and indices), leaves and inner nodes."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


def _get(node, path):
    for k in path:
        node = node[k]
    return node


def _mutate(draw, base, values):
    """One random mutation of ``base`` (a deep copy) with ``values``: see the module
    docstring."""
    data = copy.deepcopy(base)
    paths = list(_paths(data))
    op = draw(
        st.sampled_from(
            ["set", "scale", "negate", "length", "delete", "extra", "section", "replace"]
        )
    )
    path = draw(st.sampled_from(paths))
    parent, key = _get(data, path[:-1]), path[-1]
    value = parent[key]
    if op == "set":
        parent[key] = draw(values)
    elif op == "scale" and isinstance(value, (int, float)) and not isinstance(value, bool):
        factor = draw(st.sampled_from([-1.0, 1.0])) * float(f"1e{draw(st.integers(-330, 310))}")
        try:
            parent[key] = value * factor
        except OverflowError:
            parent[key] = math.inf
    elif op == "negate" and isinstance(value, (int, float)) and not isinstance(value, bool):
        parent[key] = -value
    elif op == "length" and isinstance(value, list):
        if value and draw(st.booleans()):
            value.pop()
        else:
            value.extend(draw(st.lists(st.floats(-10, 10), min_size=1, max_size=3)))
    elif op == "delete":
        del parent[key]
    elif op == "extra" and isinstance(value, dict):
        value[draw(st.text(min_size=1, max_size=8))] = draw(values)
    elif op == "section":
        data[draw(st.text(min_size=1, max_size=8))] = draw(st.one_of(values, st.just({"a": 1})))
    elif op == "replace" and isinstance(value, dict):
        parent[key] = draw(
            st.one_of(st.none(), st.integers(), st.text(max_size=4), st.lists(st.integers()))
        )
    return data


@st.composite
def mutated(draw, base, values=WEIRD):
    data = base
    for _ in range(draw(st.integers(1, 3))):
        data = _mutate(draw, data, values)
    return data


def _scenario_dict(plant: str) -> dict:
    d = jaxftc.default_scenario(plant).to_dict()
    return {s: {k: v for k, v in t.items() if v is not None} for s, t in d.items()}


SCENARIOS = [_scenario_dict(p) for p in PLANTS]


@st.composite
def scenario_dicts(draw):
    data = draw(mutated(draw(st.sampled_from(SCENARIOS))))
    if draw(st.integers(0, 9)) == 0:  # another plant's kind on this plant's keys
        kind = draw(st.sampled_from([*PLANTS, "garbage", 3, None, ["cart_pole"]]))
        data.setdefault("plant", {})
        if isinstance(data["plant"], dict):
            data["plant"]["kind"] = kind
    return data


@settings(max_examples=300, deadline=None, derandomize=True)
@given(scenario_dicts())
def test_scenario_from_dict_validates_or_raises_scenario_error(data):
    """300 examples: ``Scenario.from_dict`` returns a scenario (which round-trips through its
    TOML) or raises ScenarioError with one line."""
    try:
        scenario = jaxftc.Scenario.from_dict(data)
    except ScenarioError as e:
        assert "\n" not in str(e)
        return
    assert jaxftc.Scenario.from_dict(tomllib.loads(scenario.to_toml())) == scenario


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.one_of(WEIRD, st.lists(WEIRD, max_size=3)))
def test_scenario_from_dict_of_anything(data):
    """100 examples: not even a table of sections."""
    try:
        jaxftc.Scenario.from_dict(data)
    except ScenarioError:
        pass


MONTECARLO = {
    "runs": 10,
    "chunk_size": 4,
    "seed": 3,
    "duration": 2.0,
    "switch_on": 0.5,
    "state_limit": [5.0, math.inf, 1.0, math.inf],
    "envelope_runs": 4,
    "envelope_samples": 10,
    "plant.cart_mass": {"family": "uniform", "low": 0.9, "high": 1.1},
    "friction.coulomb": {"family": "lognormal", "median": 1.0, "sigma": 0.3},
    "initial.pole_angle": {
        "family": "truncated",
        "mean": 0.0,
        "std": 0.02,
        "low": -0.05,
        "high": 0.05,
    },
    "noise_std": {"family": "fixed", "value": 1.5},
    "disturbance_std": {
        "family": "truncated",
        "mean": 1.0,
        "std": 0.1,
        "low": 0.5,
        "high": 1.5,
        "relative": True,
    },
    "initial.cart_position": {"family": "normal", "mean": 0.0, "std": 0.01},
    "friction.stribeck_velocity": {"family": "scenario"},
    "plant": {"pole_mass": 1.05},
}


def test_the_mutated_tables_are_valid():
    for data in SCENARIOS:
        jaxftc.Scenario.from_dict(data)
    from_tables(jaxftc.Scenario(), MONTECARLO)
    TuningConfig.from_table(TUNING)


@settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(mutated(MONTECARLO, weird()))
def test_montecarlo_table_validates_or_raises_scenario_error(table):
    """300 examples: ``montecarlo.config.from_tables(Scenario(), table)``, huge integers
    included (also :func:`test_huge_integer_in_a_tool_table`)."""
    try:
        from_tables(jaxftc.Scenario(), table)
    except ScenarioError:
        pass  # the CLIs print it on one line (jaxftc.cli.commandline.run)


TUNING = {
    **TuningConfig().to_dict(),
    "bounds": {"filter.forgetting_factor": [1.0, 100.0], "filter.bandwidth": [1.0, 50.0]},
    "objective": {"friction_estimate": 1.0, "tracking": 10.0},
    "heldout_seed": 7,
    "smoothing": 1e-3,
}


@settings(max_examples=300, deadline=None, derandomize=True)
@given(mutated(TUNING, weird()))
def test_tuning_table_validates_or_raises_scenario_error(table):
    """300 examples: ``tuning.config.TuningConfig.from_table(table)``, huge integers included
    (also :func:`test_huge_integer_in_a_tool_table`)."""
    try:
        TuningConfig.from_table(table)
    except ScenarioError:
        pass  # the CLIs print it on one line (jaxftc.cli.commandline.run)


HUGE = 10**400  # a TOML integer: no limit on its size


@pytest.mark.parametrize(
    "check",
    [
        lambda: from_tables(jaxftc.Scenario(), {"plant.cart_mass": HUGE}),
        lambda: from_tables(
            jaxftc.Scenario(), {"friction.coulomb": {"family": "uniform", "low": 1, "high": HUGE}}
        ),
        lambda: TuningConfig.from_table({"bounds": {"filter.bandwidth": [1, HUGE]}}),
        lambda: TuningConfig.from_table({"objective": {"tracking": HUGE}}),
    ],
    ids=["montecarlo-fixed", "montecarlo-uniform", "tuning-bounds", "tuning-objective"],
)
def test_huge_integer_in_a_tool_table(check):
    with pytest.raises(ScenarioError):
        check()


# -- paths and memory, no compile ------------------------------------------------------------


def test_output_directory_leaves_the_file_system_as_it_was(tmp_path):
    out = tmp_path / "a" / "b"
    assert output_directory(out) == out
    assert not (tmp_path / "a").exists()
    (tmp_path / "f").write_text("x")
    with pytest.raises(ScenarioError, match=r"--out '.*f': is an existing file"):
        output_directory(tmp_path / "f")
    with pytest.raises(ScenarioError, match=r"--out '.*f/x': is under '.*f', which is an exi"):
        output_directory(tmp_path / "f" / "x")
    with pytest.raises(ScenarioError, match=r"--out '/proc/jaxftc-x': cannot create"):
        output_directory("/proc/jaxftc-x")


def test_input_file(tmp_path):
    with pytest.raises(ScenarioError, match=r"--config '.*': is a directory, not a file"):
        input_file(tmp_path)
    with pytest.raises(ScenarioError, match=r"--config '.*nope.toml': file not found"):
        input_file(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match=r"--config '/dev/null': not a regular file"):
        input_file("/dev/null")


def test_check_memory_names_the_size_and_the_option():
    check_memory(10, "x", "lower y", available=100)
    with pytest.raises(ScenarioError, match=r"^x would need about 2 kB of memory, more than "):
        check_memory(2000, "x", "lower y", available=1000)


@pytest.fixture
def no_compile(monkeypatch):
    """Fail if anything reaches the closed loop's build (where compiling starts)."""

    def no_build(*a, **k):
        raise AssertionError("build() reached with bad input")

    # Import everything first: a module imported while a name is patched (tuning.run does
    # `from jaxftc import build`), or a lazy package attribute resolved then (jaxftc.build,
    # tuning.tune), would keep the patch after the test, in every later test.
    rollout, run, tuning = (import_module(m) for m in ("jaxftc.rollout", "tuning.run", "tuning"))
    assert jaxftc.build is rollout.build and tuning.tune is run.tune
    monkeypatch.setattr(jaxftc, "build", no_build)
    monkeypatch.setattr(tuning, "tune", no_build)
    monkeypatch.setattr(rollout, "build", no_build)
    monkeypatch.setattr(run, "tune", no_build)


def _one_line(capsys, *parts):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for p in parts:
        assert p in err, err
    return err


CASES = [
    (["simulate"], "--out", "simulate"),
    (["reproduce"], "--out", "reproduce"),
    (["tune", "--quiet"], "--out", "tune"),
    (["montecarlo", "--no-progress"], "--out", "montecarlo"),
]


@pytest.mark.parametrize("argv, option, name", CASES, ids=[c[2] for c in CASES])
def test_bad_paths_exit_2_before_compiling(argv, option, name, tmp_path, capsys, no_compile):
    from jaxftc import cli

    afile = tmp_path / "afile"
    afile.write_text("not a directory")
    assert cli.main([*argv, "--out", str(afile)]) == 2
    _one_line(capsys, option, str(afile), "existing file")
    assert cli.main([*argv, "--out", str(afile / "sub")]) == 2
    _one_line(capsys, option, "is under")
    assert cli.main([*argv, "--config", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    _one_line(capsys, "--config", "is a directory")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["simulate", "--set", "simulation.duration=1e6"], "lower simulation.duration"),
        (["reproduce", "--set", "simulation.duration=1e6"], "lower simulation.duration"),
        (["reproduce", "--seeds", "100000000000"], "lower --seeds"),
        (["simulate", "--set", "simulation.duration=1e9"], "simulation.duration = 1000000000.0"),
        (["montecarlo", "--runs", "1000000000000"], "lower --runs"),
        (["montecarlo", "--chunk-size", "1000000000000"], "lower --chunk-size"),
        (
            ["montecarlo", "--set", "montecarlo.envelope_samples=1000000000"],
            "montecarlo.envelope_samples",
        ),
        (["tune", "--batch", "100000000"], "lower --batch"),
    ],
)
def test_too_big_for_memory_exits_2_before_compiling(argv, words, tmp_path, capsys, no_compile):
    from jaxftc import cli

    if argv[0] == "montecarlo" and "envelope_samples" in words:
        argv = argv + ["--set", "montecarlo.duration=1e6"]
    assert cli.main([*argv, "--out", str(tmp_path / "o")]) == 2
    _one_line(capsys, words)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["simulate", "--config", "{dir}"], "--config '{dir}': is a directory"),
        (["simulate", "--out", "{file}"], "--out '{file}': is an existing file"),
        (["tune", "--grid", "-1", "--out", "{dir}/t"], "tuning.grid = -1"),
        (["montecarlo", "--out", "{file}"], "--out '{file}': is an existing file"),
    ],
)
def test_console_script_one_line_exit_2(argv, words, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    fill = {"dir": str(tmp_path), "file": str(afile)}
    argv = [a.format(**fill) for a in argv]
    proc = subprocess.run(
        [sys.executable, "-m", "jaxftc", *argv], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert words.format(**fill) in proc.stderr


HOSTILE = [
    (["simulate", "--config", "{mc}"], "[montecarlo] must be a table of key = value, got 3"),
    (["reproduce", "--config", "{tu}"], "[tuning] must be a table of key = value, got 'x'"),
    (["montecarlo", "--config", "{mc}"], "[montecarlo] must be a table of key = value, got 3"),
    (["tune", "--config", "{tu}"], "[tuning] must be a table of key = value, got 'x'"),
    (["simulate", "--config", ""], "--config '': an empty path"),
    (["simulate", "--out", ""], "--out '': an empty path"),
    (["reproduce", "--out", ""], "--out '': an empty path"),
    (["montecarlo", "--out", ""], "--out '': an empty path"),
    (["montecarlo", "--resume", ""], "--resume '': an empty path"),
    (["tune", "--out", ""], "--out '': an empty path"),
    (["tune", "--resume", ""], "--resume '': an empty path"),
    (["simulate", "--out", "{taken}"], "summary.json' is a directory; the command writes a file"),
    (["reproduce", "--out", "{taken}"], "metrics.md' is a directory; the command writes a file"),
    (["tune", "--out", "{taken}"], "tuned.json' is a directory; the command writes a file"),
    (["montecarlo", "--out", "{taken}"], "summary.json' is a directory; the command writes a"),
    (["montecarlo", "--out", "{chunks}"], "chunks' is a file; the command writes a directory"),
    (["tune", "--grid", "99999999"], "the check grid (1e+16 points) would need about 80 PB"),
    (["montecarlo", "--num-processes", "2"], "--process-id: only with --coordinator HOST:PORT"),
    (["montecarlo", "--process-id", "-1"], "--process-id: only with --coordinator HOST:PORT"),
    (["montecarlo", "--coordinator", "garbage"], "--coordinator 'garbage': must be HOST:PORT"),
    (["montecarlo", "--coordinator", "h:99999"], "--coordinator 'h:99999': must be HOST:PORT"),
    (
        ["montecarlo", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],
        "--process-id = 2: must be an integer >= 0 and < --num-processes = 2",
    ),
]


@pytest.mark.parametrize("argv, words", HOSTILE, ids=[" ".join(c[0]) for c in HOSTILE])
def test_hostile_input_exits_2_before_compiling(argv, words, tmp_path, capsys, no_compile):
    """A tool's section that is not a table, empty paths (which named the current directory),
    an output file that is a directory (found after the run: a traceback), a grid too big for
    the memory, multi-host options without their coordinator (silently ignored, or a
    traceback from jax.distributed): one line, exit 2, nothing written."""
    from jaxftc import cli

    (tmp_path / "mc.toml").write_text("montecarlo = 3\n")
    (tmp_path / "tu.toml").write_text('tuning = "x"\n')
    taken = tmp_path / "taken"
    for name in ("summary.json", "metrics.md", "tuned.json"):
        (taken / name).mkdir(parents=True)
    (tmp_path / "chunks").mkdir()
    (tmp_path / "chunks" / "chunks").write_text("")
    fill = {"mc": tmp_path / "mc.toml", "tu": tmp_path / "tu.toml", "taken": taken}
    fill["chunks"] = tmp_path / "chunks"
    argv = [a.format(**fill) for a in argv]
    if "--out" not in argv and "--resume" not in argv:
        argv += ["--out", str(tmp_path / "o")]
    work = tmp_path / "cwd"
    work.mkdir()
    before = sorted(tmp_path.rglob("*"))
    with pytest.MonkeyPatch.context() as m:
        m.chdir(work)
        assert cli.main(argv) == 2
    _one_line(capsys, words)
    assert sorted(tmp_path.rglob("*")) == before  # nothing written (the empty path: here)


def test_output_that_cannot_be_written_is_one_line_and_exit_2():
    """stdout on a full disk (``> /dev/full``) or a closed pipe: not an OSError traceback."""
    with open("/dev/full", "w") as full:
        proc = subprocess.run(
            [sys.executable, "-m", "jaxftc", "scenario"],
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
        )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == "jaxftc: error: cannot write the output: No space left on device\n"
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxftc", "scenario", "--plant", "two_mass"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    proc.stdout.close()  # the reader is gone before the first line is written
    err = proc.stderr.read()
    assert (
        proc.wait(timeout=120) == 2
        and err == "jaxftc: error: cannot write the output: Broken pipe\n"
    )
