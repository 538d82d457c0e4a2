"""Monte Carlo throughput: N runs x 20 s at 1 kHz x 4 compensators, float32, on every core.

    python -m benchmarks.montecarlo_throughput [--quick] [--runs N] [--duration S]
        [--chunk-size C] [--devices D] [--no-cli] [--first-runs K] [--json FILE] [--out DIR]

1. The whole command (unless ``--no-cli``): ``jaxftc montecarlo --runs N --dtype float32``
   exactly as a user types it (the progress bar on, its output discarded), timed from process
   start to exit, with its parts read from the run's ``run.json``: the default layout (one
   pinned process per core) ``--first-runs`` times with an empty compilation cache (a user's
   first run), the other layouts between them (``--local-processes 1``; one process with one
   XLA device per core), and the default again with the cache its first run wrote. The runs'
   tracking RMSEs are compared with the first run's.
2. The engine alone: the chunks of the Monte Carlo engine (the command's code path without the
   file writing) in this process with one XLA device per core (``--devices``) and XLA's
   default options, compiled once (compile time apart), every chunk timed.

Default: 10,000 runs x 20 s (8e8 closed-loop steps); ``--quick``: 1,000 runs x 5 s, one first
run. Writes ``montecarlo_throughput.{md,json}`` under ``--out``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from benchmarks import harness as h

FULL_SIZE_STEPS = 8e8  # 10,000 runs x 20 s at 1 kHz x 4 compensators


def engine_alone(runs: int, duration: float, chunk_size: int) -> dict:
    """Compile the Monte Carlo engine and time each of its chunks, in this process."""
    import numpy as np

    import jaxftc
    from montecarlo.config import from_tables
    from montecarlo.engine import Engine

    cfg = from_tables(
        jaxftc.Scenario(), {"duration": duration}, runs=runs, chunk_size=chunk_size, dtype="float32"
    )
    engine = Engine(jaxftc.build(cfg.scenario), cfg.distribution, cfg.seed, cfg.chunk_size)
    t0 = time.perf_counter()
    engine.compile()
    compile_s = time.perf_counter() - t0
    c = engine.chunk_size
    n_chunks = -(-runs // c)
    chunk_s, failed = [], 0
    t1, cpu1 = time.perf_counter(), time.process_time()
    for k in range(n_chunks):
        s = time.perf_counter()
        res = engine.run_chunk(k * c, min((k + 1) * c, runs))
        chunk_s.append(time.perf_counter() - s)
        failed += int(np.sum(res.status != 0))
    wall = time.perf_counter() - t1
    cpu = time.process_time() - cpu1
    steps = runs * 4 * cfg.scenario.n_steps
    computed = n_chunks * c * 4 * cfg.scenario.n_steps  # with the last chunk's padding
    return {
        "runs": runs,
        "duration_s": duration,
        "sample_time_s": cfg.scenario.simulation.sample_time,
        "compensators": 4,
        "closed_loop_steps": steps,
        "dtype": "float32",
        "devices": [str(d) for d in engine.devices],
        "chunk_size": c,
        "chunks": n_chunks,
        "compile_s": compile_s,
        "wall_s_after_compile": wall,
        "chunk_s_median": float(np.median(chunk_s)),
        "steps_per_s": steps / wall,
        "computed_steps_per_s": computed / wall,
        "runs_per_s": runs / wall,
        "failed_run_compensator_pairs": failed,
        "projected_s_for_8e8_steps": FULL_SIZE_STEPS / (computed / wall),
        "cpu_s": cpu,
        # On a shared machine the wall time includes other users' load; CPU time / devices is
        # what the same work takes with every core to itself (if nothing else limits it).
        "projected_s_for_8e8_steps_idle": FULL_SIZE_STEPS * cpu / len(engine.devices) / computed,
    }


def cli_layouts(runs: int, duration: float, cores: int, first_runs: int) -> list[dict]:
    """``jaxftc montecarlo --runs N --dtype float32`` in each layout, start to exit, with the
    parts from its ``run.json`` and its tracking RMSEs against the first run's."""
    import csv
    import subprocess
    import tempfile

    import numpy as np

    base = [sys.executable, "-m", "jaxftc", "montecarlo", "--runs", str(runs)]
    if duration != 20.0:
        base += ["--set", f"montecarlo.duration={duration}"]
    base += ["--dtype", "float32"]
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f
    )
    default = "no layout flag (the default)"
    # (label, extra arguments, extra environment, compilation cache, a first run of the
    # default): an empty cache for every run but the repeated one, which reuses the first's.
    firsts = [
        (f"{default}, first run {k}", [], {}, f"first{k}", True) for k in range(1, first_runs + 1)
    ]
    devices_env = {
        "XLA_FLAGS": f"{env['XLA_FLAGS']} --xla_force_host_platform_device_count={cores}"
    }
    others = [
        ("`--local-processes 1`: 1 process, 1 XLA device", ["--local-processes", "1"], {}, "one"),
        (
            f"`--local-processes 1`, {cores} XLA devices",
            ["--local-processes", "1"],
            devices_env,
            "devices",
        ),
        ("no layout flag, run again (compilation cache warm)", [], {}, "first1"),
    ]
    # The first runs interleaved with the others, so that a slow spell of the host does not
    # fall on one layout.
    layouts = firsts[:1]
    for k, other in enumerate(others):
        layouts += [(*other, False), *firsts[k + 1 : k + 2]]
    layouts += firsts[len(others) + 1 :]
    out, reference = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for k, (label, extra, env_extra, cache_name, first_run) in enumerate(layouts):
            d = Path(tmp) / str(k)
            t0 = time.perf_counter()
            subprocess.run(
                base + extra + ["--out", str(d)],
                env={**env, **env_extra, "JAXFTC_COMPILATION_CACHE": f"{tmp}/cache_{cache_name}"},
                check=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                cwd=h.ROOT,
            )
            wall = time.perf_counter() - t0
            run = json.loads((d / "run.json").read_text())
            with open(d / "runs.csv", newline="") as f:
                rows = list(csv.DictReader(f))
            cols = [c for c in rows[0] if c.endswith("tracking_rmse")]
            values = np.array([[float(r[c]) for c in cols] for r in rows])
            reference = values if reference is None else reference
            h.log(f"[cli] {label}: {wall:.1f} s start to exit")
            rel = np.abs(values - reference) / np.abs(reference)
            out.append(
                dict(
                    layout=label,
                    first_run_of_the_default=first_run,
                    command=" ".join(["jaxftc"] + base[3:] + extra),
                    env=env_extra,
                    run_layout=run.get("layout"),
                    processes=run["processes"],
                    devices=len(run["devices"]),
                    chunk_size=run["chunk_size"],
                    compile_s=run["compile_s"],
                    compiled_for_others=run["compiled_for_others"],
                    compute_s=run["compute_s"],
                    after_chunks_s=run["after_chunks_s"],
                    after_chunks=run.get("after_chunks"),
                    wall_s_in_run=run["wall_s"],
                    command_s=wall,
                    before_s=wall - run["wall_s"],
                    steps_per_s=run["closed_loop_steps_per_s"],
                    max_rel_diff_tracking_rmse=float(np.max(rel)),
                    median_rel_diff_tracking_rmse=float(np.median(rel)),
                    runs_rel_diff_above_1e3=int(np.sum(rel.max(axis=1) > 1e-3)),
                    runs=len(rows),
                )
            )
    return out


def main(argv=None) -> int:
    p = h.parser(__doc__.splitlines()[0], "1,000 runs x 5 s, one first run", repeats=False)
    p.add_argument("--runs", type=int, default=None, help="runs (default 10,000; --quick 1,000)")
    p.add_argument("--duration", type=float, default=None, help="horizon, s (default 20)")
    p.add_argument("--chunk-size", type=int, default=512, help="engine alone: runs per chunk")
    p.add_argument("--devices", type=int, default=os.cpu_count(), help="engine alone: devices")
    p.add_argument("--no-cli", action="store_true", help="skip the whole-command runs")
    p.add_argument(
        "--first-runs",
        type=int,
        default=None,
        help="first runs (empty compilation cache) of the default command (default 3; --quick 1)",
    )
    args = h.parse(p, argv)
    for name in ("runs", "duration", "chunk_size", "devices", "first_runs"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            p.error(f"--{name.replace('_', '-')} = {value}: must be positive")
    runs = args.runs or (1000 if args.quick else 10_000)
    duration = args.duration or (5.0 if args.quick else 20.0)
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    flags.append(f"--xla_force_host_platform_device_count={args.devices}")
    os.environ["XLA_FLAGS"] = " ".join(flags)  # before JAX starts, for the engine alone
    payload = dict(benchmark="montecarlo_throughput", quick=args.quick)
    payload.update(engine_alone(runs, duration, args.chunk_size))
    payload["provenance"] = h.provenance("float32")
    if not args.no_cli:
        first_runs = args.first_runs or (1 if args.quick else 3)
        payload["cli"] = cli_layouts(runs, duration, args.devices, first_runs)
    h.write_outputs(args, "montecarlo_throughput", *report(payload))
    return 0


def _cli_markdown(rows: list[dict]) -> list[str]:
    import numpy as np

    cold = [r for r in rows if r.get("first_run_of_the_default")]
    walls = [r["command_s"] for r in cold]
    tails = [r["after_chunks_s"] for r in cold]
    fractions = [r["after_chunks_s"] / r["command_s"] for r in cold]
    lines = [
        "## The whole command, as a user runs it",
        "",
        f"`{rows[0]['command']}`, exactly as typed (the progress bar on), timed from process "
        f"start to exit: the default layout {len(cold)} time{'s' * (len(cold) > 1)} with an empty "
        "compilation cache (a user's first run; the other layouts' runs between them), each "
        "other layout once "
        "with an empty cache, and the default again with the cache its first run left (a "
        "repeated run). Parts from `run.json`: before = start-up, imports and validation "
        "before the run begins; compile = the chunk program (in the default layout compiled "
        "once, by the first process on every core, and loaded by the other from the "
        "compilation cache: `run.json` `compiled_for_others`); compute = the chunks; tail = "
        "statistics, runs.csv, summary.json and the plots after the last chunk.",
        "",
        f"- **whole command, first runs: median {float(np.median(walls)):.1f} s** "
        f"({' / '.join(f'{w:.1f}' for w in walls)} s)",
        f"- tail in those runs {' / '.join(f'{t:.2f}' for t in tails)} s, at most "
        f"{max(fractions):.1%} of its command",
        "",
        "| layout | run.json layout | whole command (s) | before | build + compile | compute "
        "| tail | steps/s (compute) | tracking RMSEs vs the default: median / max rel. diff. "
        "| runs differing by > 1e-3 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        setup = r["wall_s_in_run"] - r["compute_s"] - r["after_chunks_s"]
        once = ", for both processes" if r["compiled_for_others"] else ""
        lines.append(
            f"| {r['layout']} | {r['run_layout']} | **{r['command_s']:.1f}** | "
            f"{r['before_s']:.1f} | {setup:.1f} (compile {r['compile_s']:.1f}{once}) | "
            f"{r['compute_s']:.1f} | {r['after_chunks_s']:.2f} | {r['steps_per_s']:.3g} | "
            f"{r['median_rel_diff_tracking_rmse']:.1e} / {r['max_rel_diff_tracking_rmse']:.1e} | "
            f"{r['runs_rel_diff_above_1e3']} of {r['runs']} |"
        )
    return lines + [
        "",
        "The default layout and `--local-processes 1` run the same one-device program and agree "
        "bit for bit (`tests/test_montecarlo_multihost.py`, float32 and float64). Several XLA "
        "devices in one process compile other kernels: in float32 a few runs round apart "
        "(a velocity within rounding of zero takes the other branch of sign(v)); in float64 "
        "they agree to 1e-12 (`tests/test_montecarlo.py`).",
        "",
    ]


def report(payload: dict):
    """``(markdown, payload)`` of a result."""
    r = payload
    ndev = len(r["devices"])
    md = [
        "# Monte Carlo throughput",
        "",
        f"Machine: {h.machine_line(r['provenance'])}.",
        "",
    ]
    if "cli" in r:
        md += _cli_markdown(r["cli"])
    md += [
        f"## The engine alone (chunks only, one process, {ndev} XLA devices)",
        "",
        f"- {r['runs']} runs x {r['duration_s']:g} s at 1 kHz x 4 compensators = "
        f"{r['closed_loop_steps']:.3g} steps, float32, chunks of {r['chunk_size']}",
        f"- compile: {r['compile_s']:.1f} s (once)",
        f"- wall after compile: **{r['wall_s_after_compile']:.1f} s** ({r['steps_per_s']:.3g} "
        f"steps/s, {r['runs_per_s']:.0f} runs/s); median chunk {r['chunk_s_median']:.2f} s",
        f"- projected for 10,000 runs x 20 s (8e8 steps): {r['projected_s_for_8e8_steps']:.1f} s",
        f"- CPU time {r['cpu_s']:.1f} s over {ndev} devices: with the cores to itself, 8e8 "
        f"steps would take about {r['projected_s_for_8e8_steps_idle']:.1f} s",
    ]
    return "\n".join(md), payload


if __name__ == "__main__":
    sys.exit(main())
