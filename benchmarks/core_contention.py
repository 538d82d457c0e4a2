"""How much the cores slow each other: the Monte Carlo's chunk program in one pinned process
alone, then in one pinned process per core at the same moment.

    python benchmarks/core_contention.py [--rounds R] [--out DIR]

Each worker process pins itself to its core (``sched_setaffinity``, one XLA CPU device),
builds the default cart-pole Monte Carlo (float32, the four compensators, chunks of 250 runs
x 20 s, the envelope recorded as ``jaxftc montecarlo`` does), compiles, waits at a start
barrier (a file), then times ``rounds`` chunks. The "alone" run has the machine to itself;
in the "together" run every core's worker times its chunks over the same period. The ratio of
the medians is what one core loses when all compute: the ceiling on the default layout's
speed-up over one process (``jaxftc montecarlo``'s one pinned process per core).

Writes ``core_contention.{md,json}`` under ``--out`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CHUNK = 250


def worker(cpu: int, go: str, rounds: int) -> None:
    os.sched_setaffinity(0, {cpu})
    import jax

    jax.config.update("jax_num_cpu_devices", 1)
    import jaxftc
    from jaxftc import scenario
    from montecarlo import config
    from montecarlo.engine import Engine

    cfg = config.from_tables(scenario.default("cart_pole"), {}, runs=10_000, dtype="float32")
    loop = jaxftc.build(cfg.scenario)
    engine = Engine(loop, cfg.distribution, cfg.seed, CHUNK, envelope_runs=256)
    engine.compile()
    Path(go + f".ready{cpu}").touch()
    while not os.path.exists(go):
        time.sleep(0.005)
    steps = CHUNK * 4 * cfg.scenario.n_steps
    out = []
    for r in range(rounds):
        t = time.perf_counter()
        engine.run_chunk(CHUNK * (r + 1), CHUNK * (r + 2))
        out.append((time.perf_counter() - t) / steps * 1e9)
    print(json.dumps({"cpu": cpu, "ns_per_run_step": out}), flush=True)


def run(cpus: list[int], rounds: int) -> list[dict]:
    """Workers on ``cpus`` started together, timed over the same period."""
    with tempfile.TemporaryDirectory() as tmp:
        go = str(Path(tmp) / "go")
        procs = [
            subprocess.Popen(
                [sys.executable, __file__, "--worker", str(c), go, str(rounds)],
                stdout=subprocess.PIPE,
                text=True,
                cwd=HERE.parent,
                env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"},
            )
            for c in cpus
        ]
        while not all(Path(go + f".ready{c}").exists() for c in cpus):
            if any(p.poll() not in (None, 0) for p in procs):
                raise RuntimeError("a worker failed")
            time.sleep(0.05)
        Path(go).touch()
        return [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]


def main() -> int:
    import argparse

    import numpy as np

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=6, help="chunks timed per worker")
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args()
    sys.path.insert(0, str(HERE))
    import _common as cm

    from jaxftc.provenance import write_json

    cpus = sorted(os.sched_getaffinity(0))
    alone = run(cpus[-1:], args.rounds)
    together = run(cpus, args.rounds)
    med_alone = float(np.median(alone[0]["ns_per_run_step"]))
    med_together = [float(np.median(w["ns_per_run_step"])) for w in together]
    result = {
        "alone_ns_per_run_step": med_alone,
        "together_ns_per_run_step": med_together,
        "slowdown": float(np.median(med_together) / med_alone),
        "speedup_ceiling": len(cpus) * med_alone / float(np.median(med_together)),
        "workers": {"alone": alone, "together": together},
        "chunk": CHUNK,
        **cm.provenance("float32"),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "core_contention.json", result)
    md = [
        "# Core contention: the Monte Carlo's chunk program, alone and on every core at once",
        "",
        f"Machine: {cm.machine_line(result)}. Regenerate: `python benchmarks/core_contention.py`.",
        "",
        f"- one pinned process alone: **{med_alone:.1f} ns** per run-step (median of "
        f"{args.rounds} chunks of {CHUNK} runs x 4 compensators x 20 s, float32)",
        f"- one pinned process per core ({len(cpus)}) at the same moment: "
        + ", ".join(f"{v:.1f}" for v in med_together)
        + " ns per run-step",
        f"- each core {result['slowdown']:.2f}x slower when all compute: the default layout's "
        f"speed-up over one pinned process is at most {result['speedup_ceiling']:.2f}x here",
        "",
    ]
    (args.out / "core_contention.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]))
        sys.exit(0)
    sys.exit(main())
