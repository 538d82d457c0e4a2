"""Multi-host Monte Carlo through jax.distributed: two local processes, one CPU device each,
give the same per-run results as one process (smoke test of the documented multi-host path)."""

import csv
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

ARGS = [
    "-m",
    "montecarlo",
    "--runs",
    "6",
    "--chunk-size",
    "4",
    "--set",
    "montecarlo.duration=0.5",
    "--dtype",
    "float64",
    "--no-progress",
]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_two_processes_match_one(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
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
    single = tmp_path / "single"
    done = subprocess.run(
        [sys.executable, *ARGS, "--out", str(single)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    a, b = _rows(multi / "runs.csv"), _rows(single / "runs.csv")
    assert len(a) == len(b) == 6
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for key in ra:
            try:
                x, y = float(ra[key]), float(rb[key])
            except ValueError:
                assert ra[key] == rb[key], key
                continue
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=0, err_msg=key)
