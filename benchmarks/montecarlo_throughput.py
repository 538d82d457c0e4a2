"""Monte Carlo throughput: N runs x 20 s at 1 kHz x 4 compensators, float32, on every core.

Goal (issue 3): 10,000 runs (8e8 closed-loop steps) in under 60 s of wall time after
compilation on a 2-core machine. The script asks XLA for one CPU device per core (sharded
chunks, as ``jaxftc montecarlo`` runs them), compiles the chunk function once (compile time
reported apart), then times every chunk of the real engine (the same code path as the CLI,
without the file writing).

    python benchmarks/montecarlo_throughput.py            # the goal: 10,000 runs
    python benchmarks/montecarlo_throughput.py --quick    # 1,000 runs x 5 s

Then, unless ``--no-cli``, the issue-12 goal: ``jaxftc montecarlo --runs N --dtype float32`` as a
user types it, timed from process start to exit (under 30 s for 10,000 runs on 2 cores, of
which under 10 % and 3 s after the last chunk), in the default layout (one pinned process per
core; ``--first-runs`` first runs, their median the goal's number) and the others
(``--local-processes 1``; one process with a device per core).

Writes ``montecarlo_throughput.md`` and ``.json`` (machine, versions) in ``--out``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    import _common as cm

    p = cm._Parser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="1,000 runs x 5 s")
    p.add_argument("--runs", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="horizon, s (default 20)")
    p.add_argument("--chunk-size", type=int, default=512)
    p.add_argument("--devices", type=int, default=os.cpu_count(), help="CPU devices (cores)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="results directory (default benchmarks/results; --quick: benchmarks/results/quick)",
    )
    p.add_argument(
        "--no-cli", action="store_true", help="skip the end-to-end CLI runs (one per layout)"
    )
    p.add_argument(
        "--first-runs",
        type=int,
        default=None,
        help="first runs (empty compilation cache) of the default command, whose median is the "
        "goal's number (default 3; --quick: 1)",
    )
    args = p.parse_args()
    if args.first_runs is not None and args.first_runs < 1:
        p.error(f"--first-runs = {args.first_runs}: must be at least 1")
    runs = args.runs or (1000 if args.quick else 10_000)
    duration = args.duration or (5.0 if args.quick else 20.0)

    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    os.environ["XLA_FLAGS"] = " ".join(
        flags + [f"--xla_force_host_platform_device_count={args.devices}"]
    )
    import numpy as np

    import jaxftc
    from jaxftc.provenance import machine, versions, write_json
    from montecarlo.config import from_tables
    from montecarlo.engine import Engine

    cfg = from_tables(
        jaxftc.Scenario(),
        {"duration": duration},
        runs=runs,
        chunk_size=args.chunk_size,
        dtype="float32",
    )
    loop = jaxftc.build(cfg.scenario)
    engine = Engine(loop, cfg.distribution, cfg.seed, cfg.chunk_size)
    t0 = time.perf_counter()
    engine.compile()
    compile_s = time.perf_counter() - t0
    c = engine.chunk_size
    n_chunks = -(-runs // c)
    chunk_s = []
    failed = 0
    t1, cpu1 = time.perf_counter(), time.process_time()
    for k in range(n_chunks):
        s = time.perf_counter()
        res = engine.run_chunk(k * c, min((k + 1) * c, runs))
        chunk_s.append(time.perf_counter() - s)
        failed += int(np.sum(res.status != 0))
    wall = time.perf_counter() - t1
    cpu = time.process_time() - cpu1
    steps = runs * 4 * cfg.scenario.n_steps
    computed_steps = n_chunks * c * 4 * cfg.scenario.n_steps  # padding of the last chunk
    result = {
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
        "computed_steps_per_s": computed_steps / wall,
        "runs_per_s": runs / wall,
        "failed_run_compensator_pairs": failed,
        "goal": "10,000 runs x 20 s x 4 compensators < 60 s after compilation (2 cores)",
        "goal_met": bool(runs >= 10_000 and duration >= 20.0 and wall < 60.0),
        "projected_s_for_goal": 8e8 / (computed_steps / wall),
        "cpu_s": cpu,
        # On a shared machine the wall time includes other users' load; CPU time / devices is
        # what the same work takes with every core to itself (if nothing else limits it).
        "projected_s_for_goal_idle": 8e8 / (computed_steps / (cpu / len(engine.devices))),
        "machine": machine(),
        "versions": versions(),
        "load_average": os.getloadavg(),
    }
    if not args.no_cli:
        first_runs = args.first_runs or (1 if args.quick else 3)
        result["cli"] = cli_layouts(runs, duration, args.devices, first_runs)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "montecarlo_throughput.json", result)
    md = [
        "# Monte Carlo throughput",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['logical_cores']} logical "
        f"cores; jax {result['versions'].get('jax')}; load average at the end "
        f"{tuple(round(x, 2) for x in result['load_average'])}. Regenerate: "
        "`python benchmarks/montecarlo_throughput.py`.",
        "",
    ]
    if "cli" in result:
        md += cli_markdown(result["cli"], runs, duration)
    md += [
        "## The engine alone (chunks only, one process, one XLA device per core)",
        "",
        f"- machine: {result['machine']['cpu']}, {result['machine']['logical_cores']} cores, "
        f"devices {len(engine.devices)}, load average at the end {result['load_average']}",
        f"- versions: jax {result['versions'].get('jax')}, "
        f"jaxlib {result['versions'].get('jaxlib')}",
        f"- {runs} runs x {duration:g} s at 1 kHz x 4 compensators = {steps:.3g} steps, float32, "
        f"chunks of {c}",
        f"- compile: {compile_s:.1f} s (once)",
        f"- wall after compile: **{wall:.1f} s** ({result['steps_per_s']:.3g} steps/s, "
        f"{result['runs_per_s']:.0f} runs/s); median chunk {result['chunk_s_median']:.2f} s",
        f"- projected for the goal (8e8 steps): {result['projected_s_for_goal']:.1f} s "
        f"(goal < 60 s): {'met' if result['projected_s_for_goal'] < 60 else 'NOT met'}",
        f"- CPU time {cpu:.1f} s over {len(engine.devices)} devices: with the cores to itself "
        f"the goal would take about {result['projected_s_for_goal_idle']:.1f} s",
        "",
    ]
    (args.out / "montecarlo_throughput.md").write_text("\n".join(md))
    print("\n".join(md))
    print(json.dumps({k: result[k] for k in ("compile_s", "wall_s_after_compile", "steps_per_s")}))
    return 0


GOAL_COMMAND_S = 30.0
"""Issue 12: ``jaxftc montecarlo --runs 10000 --dtype float32``, no other flag, under 30 s of
wall time from process start to exit on a 2-core machine, ..."""
GOAL_TAIL_FRACTION = 0.10
"""... of which what follows the last chunk (statistics, files, plots) under 10 % ..."""
GOAL_TAIL_S = 3.0
"""... and under 3 s at any size."""


def cli_layouts(runs: int, duration: float, cores: int, first_runs: int = 3) -> list[dict]:
    """``jaxftc montecarlo --runs N --dtype float32`` exactly as a user types it (the progress
    bar on; its stderr discarded), timed from process start to exit: the default layout (one
    pinned process per core) ``first_runs`` times with an empty compilation cache (a user's
    first run; the others interleaved between them, so that a slow spell of the host does not
    fall on one layout), ``--local-processes 1`` (one process, one XLA device), one process
    with one XLA device per core, and the default once more with the cache its first run
    wrote (a run repeated). Reads each run's ``run.json`` for its parts; checks the runs
    agree."""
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
    others = [
        (
            "`--local-processes 1`: 1 process, 1 XLA device",
            ["--local-processes", "1"],
            {},
            "one",
            False,
        ),
        (
            f"`--local-processes 1`, {cores} XLA devices",
            ["--local-processes", "1"],
            {"XLA_FLAGS": f"{env['XLA_FLAGS']} --xla_force_host_platform_device_count={cores}"},
            "devices",
            False,
        ),
        ("no layout flag, run again (compilation cache warm)", [], {}, "first1", False),
    ]
    layouts = firsts[:1]
    for k, other in enumerate(others):  # the first runs interleaved with the others
        layouts += [other, *firsts[k + 1 : k + 2]]
    layouts += firsts[len(others) + 1 :]
    out, reference = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for k, (label, extra, env_extra, cache_name, first_run) in enumerate(layouts):
            d = Path(tmp) / str(k)
            cache = Path(tmp) / f"cache_{cache_name}"
            t0 = time.perf_counter()
            subprocess.run(
                base + extra + ["--out", str(d)],
                env={**env, **env_extra, "JAXFTC_COMPILATION_CACHE": str(cache)},
                check=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                cwd=HERE.parent,
            )
            wall = time.perf_counter() - t0
            run = json.loads((d / "run.json").read_text())
            with open(d / "runs.csv", newline="") as f:
                rows = list(csv.DictReader(f))
            cols = [c for c in rows[0] if c.endswith("tracking_rmse")]
            values = np.array([[float(r[c]) for c in cols] for r in rows])
            if reference is None:
                reference = values
            print(f"[cli] {label}: {wall:.1f} s start to exit", file=sys.stderr)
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


def cli_markdown(rows: list[dict], runs: int, duration: float) -> list[str]:
    import numpy as np

    first = rows[0]
    goal = runs >= 10_000 and duration >= 20.0
    cold = [r for r in rows if r.get("first_run_of_the_default")]
    walls = [r["command_s"] for r in cold]
    median = float(np.median(walls))
    lines = [
        "## The whole command, as a user runs it",
        "",
        f"`{first['command']}`, exactly as typed (the progress bar on), timed from process "
        f"start to exit: the default layout {len(cold)} times with an empty compilation cache "
        "(a user's first run; the other layouts' runs between them), each other layout once "
        "with an empty cache, and the default again with the cache its first run left (a "
        "repeated run). Parts from `run.json`: before = start-up, imports and validation "
        "before the run begins; compile = the chunk program (in the default layout compiled "
        "once, by the first process on every core, and loaded by the other from the "
        "compilation cache: `run.json` `compiled_for_others`); compute = the chunks; tail = "
        "statistics, runs.csv, summary.json and the plots after the last chunk.",
        "",
    ]
    if goal:
        ok = median < GOAL_COMMAND_S
        tails = [r["after_chunks_s"] for r in cold]
        fractions = [r["after_chunks_s"] / r["command_s"] for r in cold]
        tail_ok = max(tails) < GOAL_TAIL_S and max(fractions) < GOAL_TAIL_FRACTION
        each = " / ".join(f"{w:.1f}" for w in walls)
        lines += [
            f"- **whole command, first runs: median {median:.1f} s** ({each} s; goal < "
            f"{GOAL_COMMAND_S:g} s): {'PASS' if ok else 'FAIL'}",
            f"- tail in those runs {' / '.join(f'{t:.2f}' for t in tails)} s, at most "
            f"{max(fractions):.1%} of its command (goal < {GOAL_TAIL_FRACTION:.0%} and < "
            f"{GOAL_TAIL_S:g} s): {'PASS' if tail_ok else 'FAIL'}",
            "",
        ]
    lines += [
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
    lines += [
        "",
        "The default layout and `--local-processes 1` run the same one-device program and agree "
        "bit for bit (`tests/test_montecarlo_multihost.py`, float32 and float64). Several XLA "
        "devices in one process compile other kernels: in float32 a few runs round apart "
        "(a velocity within rounding of zero takes the other branch of sign(v)); in float64 "
        "they agree to 1e-12 (`tests/test_montecarlo.py`).",
        "",
    ]
    return lines


if __name__ == "__main__":
    sys.exit(main())
