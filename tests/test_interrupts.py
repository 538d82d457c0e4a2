"""Ctrl-C (SIGINT) at any moment exits 130 with what is finished kept: never a segfault, never a
swallowed interrupt; ``jaxftc montecarlo --resume`` then completes the run."""

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

RUN = ["--set", "montecarlo.duration=2", "--set", "montecarlo.envelope_runs=8"]
READY = "import sys; from {module} import main; print('ready', flush=True); sys.exit(main())"


# Ctrl-C as a terminal delivers it: a pytest-xdist worker ignores SIGINT and a child inherits
# that, so Python would keep ignoring it and jaxftc's import-time handler (installed only over
# Python's default) would not be installed. A small interpreter restores the default and execs
# the command in the same process (not preexec_fn: forking a multithreaded JAX process).
_SIGINT_DEFAULT = (
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
)


def _python(*args) -> list[str]:
    """``python args...`` with SIGINT at its default disposition."""
    return [sys.executable, "-c", _SIGINT_DEFAULT, *args]


def _start(module: str, argv: list[str]) -> subprocess.Popen:
    """``python -m module argv`` whose stdout says ``ready`` once its imports are done (a
    Ctrl-C during the interpreter's own imports is Python's, before any jaxftc code runs)."""
    code = READY.format(module=module)
    return subprocess.Popen(
        _python("-c", code, *argv),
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


def _resume(out: Path) -> str:
    proc = subprocess.run(
        [sys.executable, "-m", "montecarlo", "--resume", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "summary.json").exists() and (out / "run.json").exists()
    return proc.stderr


def test_montecarlo_interrupted_after_the_first_chunk_keeps_it_and_resumes(tmp_path):
    out = tmp_path / "mc"
    # 100 chunks: with one process per core (the default) the chunks go fast; the interrupt
    # comes once both processes compute (a few chunks saved). 20 s runs: a chunk takes long
    # enough (tens of ms with single-kernel loops) that most are left when it comes.
    argv = ["--runs", "1600", "--chunk-size", "16", "--no-progress", "--out", str(out), *RUN]
    argv += ["--set", "montecarlo.duration=20"]
    proc = _start("montecarlo.cli", argv)
    chunks = out / "chunks"
    _wait_for(lambda: chunks.is_dir() and len(list(chunks.glob("c*.npz"))) >= 4, proc)
    rc, err = _interrupt(proc)
    assert rc == 130, err
    last = err.rstrip().splitlines()[-1]
    assert "Traceback" not in err and last.startswith("jaxftc: interrupted"), err
    assert f"jaxftc montecarlo --resume {out} completes the run" in last, last  # how to go on
    saved = sorted(p.name for p in chunks.iterdir())
    assert 4 <= len(saved) < 100 and all(n.endswith(".npz") for n in saved), saved
    assert not (out / "summary.json").exists()
    # The default layout's other process (one per core) stopped with the first one.
    assert _processes_of(out) == [], _processes_of(out)
    err = _resume(out)
    runs_saved = 16 * len(saved)
    assert f"resuming {out}: {runs_saved} of 1600 runs ({len(saved)} of 100 chunks)" in err, err
    assert len(list(chunks.glob("c*.npz"))) == 100


def _processes_of(out: Path) -> list[int]:
    """Live processes whose command line names ``out`` (the run's local processes)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if str(out).encode() in argv and b"--worker" in argv:
                found.append(int(entry.name))
    return found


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
    # The first progress line says the layout: two chunks, one process per core (up to two).
    first = "".join(err_seen).splitlines()[0]
    cores = min(len(os.sched_getaffinity(0)), 2)
    layout = "2 processes pinned to one core each" if cores == 2 else "1 process, 1 XLA device"
    assert first.startswith("montecarlo: 16 runs x 4 compensators, " + layout), first
    time.sleep(0.5)
    os.set_blocking(proc.stderr.fileno(), True)
    rc, err = _interrupt(proc)
    err = "".join(err_seen) + err
    assert rc == 130, err
    assert "Traceback" not in err and "stopping at the next safe point" in err, err
    _resume(out)


COMPARE = ["--plant", "two_mass", "--estimators", "nlga,eso", "--tune-steps", "2"]
COMPARE += ["--batch", "2", "--runs", "6", "--no-progress", "--set", "montecarlo.duration=2.0"]
COMPARE += ["--set", "plant.kind=two_mass"]


def test_compare_interrupted_while_both_processes_tune_stops_both_and_resumes(tmp_path):
    """Ctrl-C once the first tuning is saved, the other process still tuning: exit 130, the
    last line saying how to continue, no process of the comparison left; the rerun says that
    it resumes and from where (the jobs done, the tunings begun), keeps the saved tuning (not
    rewritten) and completes the leaderboard."""
    out = tmp_path / "cmp"
    two = ["--local-processes", str(min(2, len(os.sched_getaffinity(0))))]
    proc = _start("tuning.compare.cli", [*COMPARE, *two, "--out", str(out)])
    tuned = out / "two_mass" / "tune"
    _wait_for(lambda: tuned.is_dir() and any(tuned.glob("*/tuned.json")), proc)
    first = next(tuned.glob("*/tuned.json"))
    stamp = first.stat().st_mtime_ns
    rc, err = _interrupt(proc)
    assert rc == 130, err
    last = err.rstrip().splitlines()[-1]
    assert "Traceback" not in err and last == (
        f"jaxftc: interrupted (finished jobs and saved steps kept in {out}; the same command "
        "continues)"
    ), err
    # The other process got the interrupt too, also where the first one quit at once (a
    # Ctrl-C during an import): it stops at its next Python step, within seconds.
    t0 = time.monotonic()
    while _processes_of(out) and time.monotonic() - t0 < 60:
        time.sleep(0.1)
    assert _processes_of(out) == [], _processes_of(out)
    assert not (out / "leaderboard.json").exists()
    # What the rerun finds: the tunings done, and those begun (their saved steps).
    done = sorted(p.parent.name for p in tuned.glob("*/tuned.json"))
    begun = [k for k in ("nlga", "eso") if (tuned / k / "checkpoint.json").exists()]
    begun = [k for k in begun if k not in done]
    assert done, "no tuning done before the interrupt"
    rerun = subprocess.run(
        [sys.executable, "-m", "tuning.compare", *COMPARE, *two, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert rerun.returncode == 0, rerun.stderr
    said = f"compare: resuming {out}: {len(done)} of 4 jobs done"
    if begun:
        said += "; continuing from their saved steps and chunks: " + ", ".join(
            f"two_mass tuning of {k}" for k in begun
        )
    assert said in rerun.stderr.splitlines(), rerun.stderr
    assert first.stat().st_mtime_ns == stamp
    assert len(list(tuned.glob("*/tuned.json"))) == 2
    assert (out / "leaderboard.json").exists() and not (out / "claims").exists()


def test_simulate_interrupted_exits_130_without_a_traceback(tmp_path):
    proc = _start("jaxftc.cli", ["simulate", "--out", str(tmp_path / "sim")])
    _wait_for(lambda: proc.stdout.readline().strip() == "ready", proc)
    time.sleep(1.0)  # parsing, validation, building or compiling
    rc, err = _interrupt(proc)
    assert rc == 130, err
    assert "Traceback" not in err and err.rstrip().endswith("jaxftc: interrupted"), err


TUNE = [
    "--set",
    "montecarlo.duration=1.0",
    "--set",
    "montecarlo.switch_on=0.5",
    "--set",
    "tuning.gradient_tolerance=0",
    "--batch",
    "4",
    "--heldout-batch",
    "4",
    "--steps",
    "40",
    "--grid",
    "0",
]
"""A step takes a few ms: the interrupt sent once three are saved (looked for every 10 ms) comes
well before the fortieth (with 16 steps of a batch of 2 the run could end before it came)."""


def _evaluations(path: Path) -> int:
    try:
        return len(json.loads(path.read_text())["evaluations"])
    except (OSError, ValueError, KeyError):
        return 0


def test_tune_interrupted_saves_a_checkpoint_and_resumes_to_the_uninterrupted_result(
    tmp_path, capsys
):
    """Ctrl-C during the optimisation: exit 130 with one line, the checkpoint keeps the steps
    done; ``--resume`` says that it resumes and from which step, completes the run, and its
    result is the uninterrupted run's (same seed): the saved objective values and gradients
    are replayed, so the optimiser's state is rebuilt exactly. Tolerance: 1e-12 relative (the
    values are in fact bitwise equal)."""
    from tuning.cli import main as tune_main

    out, whole = tmp_path / "tune", tmp_path / "whole"
    proc = _start("tuning.cli", [*TUNE, "--out", str(out)])
    sent = []

    def interrupt_after_3_steps():
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 300:
            if _evaluations(out / "checkpoint.json") >= 3:
                proc.send_signal(signal.SIGINT)
                sent.append(True)
                return
            time.sleep(0.01)

    watcher = threading.Thread(target=interrupt_after_3_steps, daemon=True)
    watcher.start()
    # Meanwhile the uninterrupted run, here (it compiles what the resumed run then reuses).
    assert tune_main([*TUNE, "--quiet", "--out", str(whole)]) == 0
    watcher.join(300)
    _, err = proc.communicate(timeout=300)
    assert sent, "the run ended before the interrupt: the test proves nothing"
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if not ln.startswith(("tuning ", "step "))]
    assert lines == [
        f"jaxftc: interrupted (saved: {out}/checkpoint.json; jaxftc tune --resume {out} continues)"
    ], err
    saved = json.loads((out / "checkpoint.json").read_text())
    done = len(saved["evaluations"])
    assert 3 <= done < 41 and not saved["complete"] and len(saved["history"]) == done
    assert not (out / "tuned.json").exists()

    capsys.readouterr()
    assert tune_main(["--resume", str(out)]) == 0
    head = capsys.readouterr().err.splitlines()[0]
    assert head.startswith("tuning ") and head.endswith(
        f"; resuming {out}: steps 0 to {done - 1} saved"
    ), head
    resumed = json.loads((out / "tuned.json").read_text())
    straight = json.loads((whole / "tuned.json").read_text())
    assert resumed["resumed"] and not straight["resumed"]
    a, b = resumed["optimisation"], straight["optimisation"]
    assert a["steps_taken"] == b["steps_taken"] == 40 and a["reason"] == b["reason"]
    for x, y in zip(a["history"], b["history"], strict=True):
        assert x["values"].keys() == y["values"].keys()
        for k in x["values"]:
            assert math.isclose(x["values"][k], y["values"][k], rel_tol=1e-12), (x, y)
        assert math.isclose(x["objective"], y["objective"], rel_tol=1e-12)
    for k, v in straight["tuned"].items():
        assert math.isclose(resumed["tuned"][k], v, rel_tol=1e-12)
    ev_a, ev_b = resumed["evaluation"]["heldout_exact"], straight["evaluation"]["heldout_exact"]
    assert math.isclose(ev_a["tuned"]["objective"], ev_b["tuned"]["objective"], rel_tol=1e-12)
    assert json.loads((out / "checkpoint.json").read_text())["complete"]
    # the steps before the interrupt were replayed, not recomputed
    resumed_checkpoint = json.loads((out / "checkpoint.json").read_text())
    assert resumed_checkpoint["evaluations"][:done] == saved["evaluations"]


@pytest.mark.parametrize(
    "command",
    [["-m", "montecarlo", "--runs", "8"], ["-m", "jaxftc", "simulate"]],
    ids=["before-run", "in-run"],
)
def test_interrupted_while_importing_exits_130_with_one_line(command, tmp_path):
    """Ctrl-C while JAX imports. ``python -m montecarlo`` imports it (and the Monte Carlo's
    modules, about a second more after jaxlib's library is mapped) before ``run()`` installs
    its handler: jaxftc's import-time handler quits; ``jaxftc simulate`` imports it inside
    ``run()``, whose handler quits at once inside an import (a KeyboardInterrupt raised there
    reached numpy's or jaxlib's C initialisation: a traceback printed from it, or a segfault).
    The interrupt is sent as soon as jaxlib shows in the process's memory map."""
    proc = subprocess.Popen(
        _python(*command, "--out", str(tmp_path / "o")),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    maps = Path(f"/proc/{proc.pid}/maps")

    def importing_jax():
        try:
            return "/jaxlib/" in maps.read_text()
        except OSError:
            return False

    _wait_for(importing_jax, proc, timeout=120)
    rc, err = _interrupt(proc)
    assert rc == 130 and err == "jaxftc: interrupted\n", (rc, err)
    assert not (tmp_path / "o").exists()


SWALLOWED = """
import signal, sys, weakref
from jaxftc.cli.commandline import run
class X:
    pass
def command(_):
    x = X()
    r = weakref.ref(x, lambda ref: signal.raise_signal(signal.SIGINT))
    del x  # the callback's KeyboardInterrupt is one Python ignores (as in XLA's gc callback)
    print("went on", flush=True)
    return 0
sys.exit(run(command, None))
"""


def test_an_interrupt_raised_where_python_ignores_it_quits_at_once():
    """Not an 'Exception ignored' traceback and a command that goes on to the end."""
    proc = subprocess.run(
        _python("-c", SWALLOWED),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (proc.returncode, proc.stdout, proc.stderr) == (130, "", "jaxftc: interrupted\n")
