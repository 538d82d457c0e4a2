"""Where a rollout step's time goes, kernel by kernel: XLA:CPU's own trace of one call.

    python benchmarks/profile_rollout.py [--batch B] [--steps N] [--dtype D]
        [--noise-stream S] [--out DIR]
    python benchmarks/profile_rollout.py --compare per_step,counter [--batches 1,64,1024,4096]
        [--rounds R] [--dtype D] [--out DIR]

Runs ``vmap(jaxftc.rollout_metrics)`` at one batch size in a worker pinned to one core (as the
``one-core`` mode of the throughput benchmarks), with ``--xla_cpu_enable_xprof_traceme`` so
that XLA records every kernel it runs, traces one call with ``jax.profiler.trace`` and sums the
recorded kernels by name (``jax.profiler.ProfileData``). Reports the time per run-step of each
kernel (ns per element per call; every kernel of the loop body runs once per step over the
batch) and which of them hash or transform the noise (the hashes' ``xor``, ``erf_inv``'s
``log-plus-one``, the counter stream's inverse CDF's ``log``), from the compiled HLO. Tracing
adds a little time per kernel; the untraced
time per run-step is given too.

Writes ``profile_rollout.md`` and ``.json`` under ``--out`` (``profile_rollout_STREAM.*`` for a
``--noise-stream`` other than ``per_step``).

``--compare`` instead times whole rollouts untraced, one program per noise stream and batch
size, in one pinned worker: ``--rounds`` interleaved rounds (each stream once per round, in
turn), reported as the median ns per run-step of each and the median of the per-round ratios
to the first stream; with the load average before and after. Writes
``profile_rollout_compare.md`` and ``.json``.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import re
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as cm  # noqa: E402


def fusion_contents(hlo_text: str) -> dict[str, collections.Counter]:
    """Opcode counts of each fusion's computation, by fusion instruction name."""
    comps = {
        name: collections.Counter(re.findall(r"= \S+ ([a-z][\w\-]*)\(", body))
        for name, body in re.findall(r"\n%([\w.\-]+) \([^\n]*\{\n(.*?)\n\}", hlo_text, re.S)
    }
    out = {}
    for inst, called in re.findall(
        r"%([\w.\-]+) = [^\n]*? fusion\([^\n]*calls=%([\w.\-]+)", hlo_text
    ):
        out[inst] = comps.get(called, collections.Counter())
    return out


def _loop(spec: dict, n_steps: int, noise_stream: str):
    import jaxftc

    scenario = jaxftc.Scenario().with_overrides(
        {
            "simulation.duration": n_steps * 1e-3,
            "compensator.switch_on": 0.0,
            "simulation.dtype": spec["dtype"],
        }
    )
    return jaxftc.build(scenario).with_config(noise_stream=noise_stream)


def compare_steps(batch: int) -> int:
    """Steps per timed call at ``batch``: about 2**20 run-steps, 256 to 8192 steps."""
    return min(8192, max(256, (1 << 20) // batch))


def compare_worker(spec: dict) -> dict:
    import jax

    if spec["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    import jaxftc

    load_before = os.getloadavg()
    streams = spec["compare"]
    rows = []
    for batch in spec["batches"]:
        n = compare_steps(batch)
        keys = jax.random.split(jax.random.key(0), batch)
        fns = {}
        for stream in streams:
            loop = _loop(spec, n, stream)
            f, _ = cm.compile_jax(jax.vmap(jaxftc.rollout_metrics, in_axes=(None, 0)), loop, keys)
            fns[stream] = partial(f, loop, keys)
        times = cm.interleaved(fns, spec["rounds"])
        ns = {k: [1e9 * t / (batch * n) for t in v] for k, v in times.items()}
        rows.append(
            dict(
                batch=batch,
                steps=n,
                ns_per_run_step={k: cm.median(v) for k, v in ns.items()},
                ratio_to_first={k: cm.paired_ratio(v, ns[streams[0]]) for k, v in ns.items()},
                rounds_ns=ns,
            )
        )
    return dict(
        spec=spec,
        rows=rows,
        load_average_before=load_before,
        load_average_after=os.getloadavg(),
        provenance=cm.provenance(spec["dtype"]),
        cpus_allowed=sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    )


def compare_main(args) -> int:
    streams = args.compare.split(",")
    spec = dict(
        compare=streams,
        batches=[int(b) for b in args.batches.split(",")],
        rounds=args.rounds,
        dtype=args.dtype,
    )
    res = cm.run_worker(Path(__file__), spec, cm.xla_env("one-core", 1), pin=True)
    prov = res["provenance"]
    table = [
        [r["batch"], r["steps"]]
        + [r["ns_per_run_step"][s] for s in streams]
        + [r["ratio_to_first"][s] for s in streams[1:]]
        for r in res["rows"]
    ]
    md = "\n".join(
        [
            "# Whole rollout per noise stream (untraced, interleaved rounds)",
            "",
            f"Machine: {cm.machine_line(prov)}. One XLA CPU device, worker pinned to one core "
            f"(CPUs allowed: {res['cpus_allowed']}). {args.dtype}, cart-pole default scenario "
            f"(compensation from t = 0), `vmap(jaxftc.rollout_metrics)`, {args.rounds} "
            "interleaved rounds; medians. Load average (1/5/15 min) before "
            + "/".join(f"{x:.2f}" for x in res["load_average_before"])
            + ", after "
            + "/".join(f"{x:.2f}" for x in res["load_average_after"])
            + ".",
            "",
            cm.markdown_table(
                ["batch", "steps"]
                + [f"{s} ns per run-step" for s in streams]
                + [f"{s} / {streams[0]} (median of per-round ratios)" for s in streams[1:]],
                table,
            ),
        ]
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "profile_rollout_compare.md").write_text(md + "\n")
    (args.out / "profile_rollout_compare.json").write_text(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    print(md)
    return 0


def worker(spec: dict) -> dict:
    if "compare" in spec:
        return compare_worker(spec)
    import jax

    if spec["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    from jax.profiler import ProfileData

    import jaxftc

    batch, n = spec["batch"], spec["steps"]
    loop = _loop(spec, n, spec["noise_stream"])
    keys = jax.random.split(jax.random.key(0), batch)
    f, compile_s = cm.compile_jax(jax.vmap(jaxftc.rollout_metrics, in_axes=(None, 0)), loop, keys)
    contents = fusion_contents(f.as_text())
    cm.block(f(loop, keys))
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        cm.block(f(loop, keys))
        times.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            cm.block(f(loop, keys))
            traced_s = time.perf_counter() - t0
        data = ProfileData.from_file(glob.glob(d + "/**/*.xplane.pb", recursive=True)[0])
        total, calls = collections.Counter(), collections.Counter()
        for plane in data.planes:
            for line in plane.lines:
                for ev in line.events:
                    if ev.name in contents or ev.name.startswith(("copy", "wrapped_")):
                        total[ev.name] += ev.duration_ns
                        calls[ev.name] += 1
    kernels = []
    for name, ns in total.most_common():
        ops = contents.get(name, collections.Counter())
        kernels.append(
            dict(
                name=name,
                calls=calls[name],
                ns_per_run_step=ns / (batch * n),
                ops=sum(ops.values()),
                threefry_xor=ops.get("xor", 0),
                multiply=ops.get("multiply", 0),
                erf_inv=ops.get("log-plus-one", 0),
                log=ops.get("log", 0),
            )
        )
    return dict(
        spec=spec,
        compile_s=compile_s,
        ns_per_run_step=1e9 * cm.median(times) / (batch * n),
        traced_ns_per_run_step=1e9 * traced_s / (batch * n),
        kernels=kernels,
        kernels_per_iteration=cm.loop_body_ops(f.as_text()),
        provenance=cm.provenance(spec["dtype"]),
        cpus_allowed=sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    )


def main(argv=None) -> int:
    p = cm.parser(__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--steps", type=int, default=256)
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument(
        "--noise-stream",
        choices=("per_step", "counter", "block"),
        default="per_step",
        help="LoopConfig.noise_stream of the profiled loop (default per_step)",
    )
    p.add_argument(
        "--compare",
        default=None,
        help="comma-separated noise streams: time whole rollouts of each, interleaved",
    )
    p.add_argument("--batches", default="1,64,1024,4096", help="with --compare")
    p.add_argument("--rounds", type=int, default=7, help="with --compare: interleaved rounds")
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    if args.compare:
        return compare_main(args)
    spec = dict(
        batch=args.batch, steps=args.steps, dtype=args.dtype, noise_stream=args.noise_stream
    )
    env = cm.xla_env("one-core", 1)
    env["XLA_FLAGS"] += " --xla_cpu_enable_xprof_traceme=true"
    res = cm.run_worker(Path(__file__), spec, env, pin=True)
    ks = res["kernels"]
    per_step = sum(k["ns_per_run_step"] for k in ks)
    noise = [k for k in ks if k["threefry_xor"] or k["erf_inv"] or k.get("log")]
    noise_ns = sum(k["ns_per_run_step"] for k in noise)
    rows = [
        [
            k["name"],
            k["calls"],
            k["ns_per_run_step"],
            k["ops"],
            k["threefry_xor"],
            k["erf_inv"],
            k["log"],
        ]
        for k in ks[:25]
    ]
    prov = res["provenance"]
    md = "\n".join(
        [
            "# Rollout step, kernel by kernel (XLA:CPU trace)",
            "",
            f"Machine: {cm.machine_line(prov)}. One XLA CPU device, worker pinned to one core "
            f"(CPUs allowed: {res['cpus_allowed']}). {args.dtype}, batch {args.batch}, "
            f"{args.steps} steps, noise stream `{args.noise_stream}`.",
            "",
            f"- untraced: {res['ns_per_run_step']:.1f} ns per run-step; traced: "
            f"{res['traced_ns_per_run_step']:.1f} ns, of which the kernels below "
            f"{per_step:.1f} ns (the rest is the thunk executor between kernels)",
            f"- {len(ks)} distinct kernels ran "
            f"({res['kernels_per_iteration']['fusion']} fusions and "
            f"{res['kernels_per_iteration']['copy']} copies in the loop body, once per step)",
            f"- the noise (kernels holding hash `xor`s, erf_inv or log): {len(noise)} kernels, "
            f"{noise_ns:.1f} ns per run-step ({100 * noise_ns / per_step:.0f} % of the kernels' "
            "time); five standard normals per sample, "
            + {
                "per_step": "bit-identical to `jax.random.normal`",
                "counter": "the counter stream (lowbias32 x2 hash, AS 241 inverse CDF)",
                "block": "drawn before the loop (`jax.random.normal`)",
            }[args.noise_stream],
            "",
            cm.markdown_table(
                [
                    "kernel",
                    "calls",
                    "ns per run-step",
                    "HLO ops",
                    "xor ops",
                    "erf_inv",
                    "log",
                ],
                rows,
            ),
            "",
            "The 25 most expensive kernels. A Threefry-2x32 hash is 20 rounds with one `xor` "
            "each (plus key schedule): a kernel with ~20 `xor` computes one hash per element; "
            "the counter stream's hash has 7 `xor` and its inverse CDF one `log`.",
        ]
    )
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "profile_rollout" + ("" if args.noise_stream == "per_step" else f"_{args.noise_stream}")
    (args.out / f"{stem}.md").write_text(md + "\n")
    (args.out / f"{stem}.json").write_text(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
