"""The process layouts give the same per-run results as one process: the default one pinned
process per core sharing the chunks (bit for bit, float64 and float32: every process runs the
same one-device program), and the documented multi-host path through jax.distributed (two
local processes started by hand, one CPU device each; float64 to 1e-12)."""

import csv
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from jaxftc.cli import layout
from jaxftc.cli.layout import SINGLE_KERNEL_LOOPS, WIDE_VECTORS
from montecarlo import store

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

ARGS = [
    "-m",
    "montecarlo",
    "--runs",
    "6",
    "--chunk-size",
    "4",
    "--set",
    "montecarlo.duration=0.5",
    "--set",
    "montecarlo.envelope_runs=5",  # recorded in chunk 0 (4 runs) and chunk 1 (1 run)
    "--set",
    "montecarlo.envelope_samples=10",
    "--no-progress",
]
F64 = ["--dtype", "float64"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _assert_same_runs(a, b, rtol=1e-12):
    assert len(a) == len(b) == 6
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for key in ra:
            try:
                x, y = float(ra[key]), float(rb[key])
            except ValueError:
                assert ra[key] == rb[key], key
                continue
            np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=key)


def _envelope(out):
    """The recorded runs' arrays, from the chunk files."""
    found = {}
    for path in sorted((out / "chunks").glob("c*.npz")):
        with np.load(path) as z:
            for name in z.files:
                if name.startswith("envelope.") and name != "envelope.time":
                    found.setdefault(name, []).append(z[name])
    return {k: np.concatenate(v) for k, v in found.items()}


_CACHE = {}  # one compilation cache for this module's commands


@pytest.fixture(autouse=True, scope="module")
def _compilation_cache(tmp_path_factory):
    _CACHE["dir"] = str(tmp_path_factory.mktemp("xla-cache"))


def _env():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    return env | {"JAXFTC_COMPILATION_CACHE": _CACHE["dir"]}


def _run(argv, out):
    done = subprocess.run(
        [sys.executable, *ARGS, *argv, "--out", str(out)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return done


_SINGLE = {}


def _single(dtype, tmp_path_factory):
    """One process (``--local-processes 1``): the reference layout, run once per dtype."""
    if dtype not in _SINGLE:
        out = tmp_path_factory.mktemp(f"single_{dtype}")
        _run(["--dtype", dtype, "--local-processes", "1"], out)
        run = json.loads((out / "run.json").read_text())
        assert run["processes"] == 1 and run["layout"] == "1 process, 1 XLA device"
        assert run["compiled_for_others"] is False
        # The command compiles its loops as single kernels, and says so.
        assert run["single_kernel_loops"] is True
        assert SINGLE_KERNEL_LOOPS in run["machine"]["xla_flags"].split()
        # and over 512-bit vectors where the CPU has them
        assert run["wide_vectors"] is layout.has_avx512()
        assert (WIDE_VECTORS in run["machine"]["xla_flags"].split()) is layout.has_avx512()
        _SINGLE[dtype] = out
    return _SINGLE[dtype]


@pytest.fixture(params=["float64", "float32"])
def single(request, tmp_path_factory):
    return request.param, _single(request.param, tmp_path_factory)


@pytest.fixture
def single_rows(tmp_path_factory):
    return _rows(_single("float64", tmp_path_factory) / "runs.csv")


@pytest.mark.slow
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the default layout needs 2 cores")
def test_default_layout_is_a_process_per_core_and_matches_one(tmp_path, single):
    dtype, one = single
    out = tmp_path / "default"
    _run(["--dtype", dtype], out)  # no layout option: one pinned process per core
    run = json.loads((out / "run.json").read_text())
    cores = len(os.sched_getaffinity(0))
    assert run["processes"] == 2 == min(cores, 2)  # 2 chunks: no more processes than that
    assert run["layout"] == "2 processes pinned to one core each, 1 XLA device each"
    assert run["chunks_computed_here"] <= 2
    # The first process compiled the chunk program, the other loaded it; its mark is gone.
    assert run["compiled_for_others"] is True and not store.compiled_mark(out).exists()
    # The two processes shared the figures: each drawn by one of them, listed as one process
    # lists them, no claim left behind.
    single_run = json.loads((one / "run.json").read_text())
    assert run["plots"] == single_run["plots"] and len(run["plots"]) == 5
    by = run["after_chunks"]["figures_by_process"]
    assert [f"{n}.png" for n in by] == run["plots"] and set(by.values()) <= {0, 1}
    assert all((out / name).stat().st_size > 1000 for name in run["plots"])
    assert not list((out / "chunks").glob("plot*"))
    # Bit for bit, in either dtype: the same one-device program ran the runs.
    assert _rows(out / "runs.csv") == _rows(one / "runs.csv")
    got, want = _envelope(out), _envelope(one)
    assert got.keys() == want.keys() and got
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


_PINNED_LATER = """
import os, jax
from jaxftc.cli import layout
layout.pin_first(now=False)
jax.numpy.ones(3).block_until_ready()  # JAX starts its backend and thread pools
cpus = layout.usable_cpus()
def affinities():
    return {tuple(sorted(os.sched_getaffinity(int(t)))) for t in os.listdir("/proc/self/task")}
before = affinities()
layout.pin_every_thread()
print(len(jax.devices()), before == {tuple(cpus)}, affinities() == {(cpus[0],)},
      len(os.listdir("/proc/self/task")))
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning needs 2 cores to show")
def test_a_first_process_pinned_later_starts_on_every_core_then_pins_every_thread():
    """The first process of the default layout compiles on every core (JAX's thread pools
    started unpinned, one XLA device), then pins all its threads, XLA's among them, to one."""
    done = subprocess.run(
        [sys.executable, "-c", _PINNED_LATER], env=_env(), capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    devices, unpinned, pinned, threads = done.stdout.split()
    assert (devices, unpinned, pinned) == ("1", "True", "True") and int(threads) > 2


def test_the_users_backend_options_are_left_alone_and_float64_agrees(tmp_path, single_rows):
    """XLA_FLAGS that already pass backend options or a vector width are not touched (here
    XLA's own defaults, a 1024-byte loop threshold and 256-bit vectors: the loops compile XLA's
    default way), and float64 runs compiled either way agree to 1e-12."""
    own = (
        "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1024"
        " --xla_cpu_prefer_vector_width=256"
    )
    out = tmp_path / "own"
    done = subprocess.run(
        [sys.executable, *ARGS, *F64, "--local-processes", "1", "--out", str(out)],
        env={**_env(), "XLA_FLAGS": own},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["single_kernel_loops"] is False and run["wide_vectors"] is False
    assert run["machine"]["xla_flags"] == own
    _assert_same_runs(_rows(out / "runs.csv"), single_rows)


def test_single_kernel_loops_only_before_the_backend_and_not_over_the_users(monkeypatch):
    monkeypatch.setattr(layout, "backend_started", lambda: False)
    monkeypatch.setattr(layout, "cpu_only", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_min_max=false")
    assert layout.single_kernel_loops()
    assert os.environ["XLA_FLAGS"].split() == [
        "--xla_cpu_enable_fast_min_max=false",
        SINGLE_KERNEL_LOOPS,
    ]
    assert layout.single_kernel_loops()  # once only
    assert os.environ["XLA_FLAGS"].count(SINGLE_KERNEL_LOOPS) == 1
    own = "--xla_backend_extra_options=foo=1"
    monkeypatch.setenv("XLA_FLAGS", own)
    assert not layout.single_kernel_loops() and os.environ["XLA_FLAGS"] == own
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(layout, "backend_started", lambda: True)
    assert not layout.single_kernel_loops() and "XLA_FLAGS" not in os.environ
    monkeypatch.setattr(layout, "backend_started", lambda: False)
    monkeypatch.setattr(layout, "cpu_only", lambda: False)  # an accelerator: not its option
    assert not layout.single_kernel_loops() and "XLA_FLAGS" not in os.environ


def test_wide_vectors_only_on_avx512_before_the_backend_and_not_over_the_users(monkeypatch):
    monkeypatch.setattr(layout, "backend_started", lambda: False)
    monkeypatch.setattr(layout, "cpu_only", lambda: True)
    monkeypatch.setattr(layout, "has_avx512", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", SINGLE_KERNEL_LOOPS)
    assert layout.wide_vectors() and layout.wide_vectors()  # once only
    assert os.environ["XLA_FLAGS"].split() == [SINGLE_KERNEL_LOOPS, WIDE_VECTORS]
    assert layout.loops_text() == "loops as single kernels, 512-bit vectors"
    own = "--xla_cpu_prefer_vector_width=128"
    monkeypatch.setenv("XLA_FLAGS", own)
    assert not layout.wide_vectors() and os.environ["XLA_FLAGS"] == own
    monkeypatch.delenv("XLA_FLAGS")
    for rule in ("has_avx512", "cpu_only"):  # no AVX-512; an accelerator
        monkeypatch.setattr(layout, rule, lambda: False)
        assert not layout.wide_vectors() and "XLA_FLAGS" not in os.environ
        monkeypatch.setattr(layout, rule, lambda: True)
    monkeypatch.setattr(layout, "backend_started", lambda: True)
    assert not layout.wide_vectors() and "XLA_FLAGS" not in os.environ
    assert layout.loops_text() == "default XLA loops"


def test_one_core_refuses_two_local_processes(tmp_path):
    cores = len(os.sched_getaffinity(0))
    done = subprocess.run(
        [sys.executable, *ARGS, "--out", str(tmp_path / "x"), "--local-processes", str(cores + 1)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and "--local-processes" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_two_processes_match_one(tmp_path, single_rows):
    env = _env()
    port = _free_port()
    multi = tmp_path / "multi"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                *ARGS,
                "--out",
                str(multi),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
                *F64,
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
    _assert_same_runs(_rows(multi / "runs.csv"), single_rows)
