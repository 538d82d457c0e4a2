"""Ctrl-C (SIGINT) at any moment exits 130 with what is finished kept: never a segfault, never a
swallowed interrupt; ``jaxftc montecarlo --resume`` then completes the run."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

RUN = ["--set", "montecarlo.duration=2", "--set", "montecarlo.envelope_runs=8"]
READY = "import sys; from {module} import main; print('ready', flush=True); sys.exit(main())"


def _start(module: str, argv: list[str]) -> subprocess.Popen:
    """``python -m module argv`` whose stdout says ``ready`` once its imports are done (a
    Ctrl-C during the interpreter's own imports is Python's, before any jaxftc code runs)."""
    code = READY.format(module=module)
    return subprocess.Popen(
        [sys.executable, "-c", code, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for(condition, proc, timeout=300.0):
    t0 = time.monotonic()
    while not condition():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def _interrupt(proc) -> tuple[int, str]:
    assert proc.poll() is None, "finished before the interrupt: the test proves nothing"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


def _resume(out: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "montecarlo", "--resume", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "summary.json").exists() and (out / "run.json").exists()


def test_montecarlo_interrupted_after_the_first_chunk_keeps_it_and_resumes(tmp_path):
    out = tmp_path / "mc"
    argv = ["--runs", "400", "--chunk-size", "8", "--no-progress", "--out", str(out), *RUN]
    proc = _start("montecarlo.cli", argv)
    chunks = out / "chunks"
    _wait_for(lambda: chunks.is_dir() and any(chunks.glob("c*.npz")), proc)
    rc, err = _interrupt(proc)
    assert rc == 130, err
    assert "Traceback" not in err and err.rstrip().endswith("jaxftc: interrupted"), err
    saved = sorted(p.name for p in chunks.iterdir())
    assert 1 <= len(saved) < 50 and all(n.endswith(".npz") for n in saved), saved
    assert not (out / "summary.json").exists()
    _resume(out)
    assert len(list(chunks.glob("c*.npz"))) == 50


def test_montecarlo_interrupted_in_the_tail_after_100_percent_resumes(tmp_path):
    """After the last chunk: the envelope's compile and run, the CSV, the plots (the issue's
    segfault, exit 139, and its swallowed interrupt, exit 0)."""
    out = tmp_path / "mc"
    argv = ["--runs", "16", "--chunk-size", "8", "--out", str(out), *RUN]
    proc = _start("montecarlo.cli", argv)
    err_seen = []
    os.set_blocking(proc.stderr.fileno(), False)

    def full():
        try:
            chunk = proc.stderr.read()
        except (BlockingIOError, TypeError):
            chunk = None
        if chunk:
            err_seen.append(chunk)
        return "16/16" in "".join(err_seen)

    _wait_for(full, proc)
    time.sleep(0.5)
    os.set_blocking(proc.stderr.fileno(), True)
    rc, err = _interrupt(proc)
    err = "".join(err_seen) + err
    assert rc == 130, err
    assert "Traceback" not in err and "stopping at the next safe point" in err, err
    _resume(out)


def test_simulate_interrupted_exits_130_without_a_traceback(tmp_path):
    proc = _start("jaxftc.cli", ["simulate", "--out", str(tmp_path / "sim")])
    _wait_for(lambda: proc.stdout.readline().strip() == "ready", proc)
    time.sleep(1.0)  # parsing, validation, building or compiling
    rc, err = _interrupt(proc)
    assert rc == 130, err
    assert "Traceback" not in err and err.rstrip().endswith("jaxftc: interrupted"), err
