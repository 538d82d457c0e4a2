"""Scaling of the jaxftc rollout: cost against horizon and batch size, and gradient memory with
and without rematerialisation.

    python -m benchmarks.scaling [--quick] [--repeats N] [--json FILE] [--out DIR]

1. Horizon: ``vmap(rollout_metrics)`` at a fixed batch, horizon doubled from 500 steps; time per
   call and the compiled executable's temporary memory (``memory_analysis()``).
2. Batch: the same at a fixed horizon, batch from 1 to 4096, with the default XLA flags and
   with the scan compiled into one kernel (``harness.FUSED_LOOP_FLAG``).
   For both, the log-log slope of cost against size is fitted (1 = linear) over the upper half
   of the sizes and locally between neighbours, so that the table says where it is not linear.
3. Gradient memory: ``jax.grad`` of the mean friction-estimate RMSE with respect to
   ``loop.params.filter.forgetting_factor`` (friction smoothing 1e-3 m/s, so the gradient is
   meaningful), with ``rollout_metrics(..., remat=False)`` and ``remat=True``, against the
   horizon: ``memory_analysis()`` temporaries of the compiled gradient, and the growth of the
   peak resident set while a fresh process runs it (after compilation), next to the same for the
   forward pass. The two gradients are checked equal.

float32, one XLA CPU device, every measurement in a worker process pinned to one core (XLA:CPU's
concurrent execution of a step's small kernels would otherwise make the cost erratic in the
batch). Writes ``scaling.{md,json,png}`` under ``--out``.
"""

from __future__ import annotations

import json
import math
import resource
import sys
import time
from functools import partial
from pathlib import Path

from benchmarks import harness as h

DTYPE = "float32"
SMOOTHING = 1e-3


def _loop(n: int, smoothing: float = 0.0):
    import jaxftc

    return jaxftc.build(
        jaxftc.Scenario().with_overrides(
            {
                "simulation.duration": n * 1e-3,
                "compensator.switch_on": 0.0,
                "simulation.dtype": DTYPE,
                "friction.smoothing": smoothing,
            }
        )
    )


def _forward(loop, keys):
    import jax

    import jaxftc

    return jax.vmap(jaxftc.rollout_metrics, in_axes=(None, 0))(loop, keys)


def _loss(beta, loop, keys, remat: bool):
    import jax

    import jaxftc

    lp = loop.replace(filter=loop.params.filter._replace(forgetting_factor=beta))
    m = jax.vmap(lambda k: jaxftc.rollout_metrics(lp, k, remat=remat))(keys)
    return m.friction_estimate_rmse.mean()


def _memory(compiled) -> dict:
    m = compiled.memory_analysis()
    return dict(
        temp_bytes=int(m.temp_size_in_bytes),
        argument_bytes=int(m.argument_size_in_bytes),
        output_bytes=int(m.output_size_in_bytes),
    )


def _status_kb(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_rss() -> int:
    """Reset the peak resident set (Linux ``clear_refs``) and return the current one, bytes,
    so that the peak read after a call is the call's own, not the compiler's."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass
    kb = _status_kb("VmRSS")
    return -1 if kb is None else kb * 1024


def _peak_rss_bytes() -> int:
    kb = _status_kb("VmHWM")
    if kb is None:
        kb = int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    return kb * 1024


def slopes(sizes, costs) -> dict:
    """Log-log slope of cost against size: least squares over the upper half of the sizes
    (``upper_half``), and between neighbours (``local``)."""
    xs = [math.log(s) for s in sizes]
    ys = [math.log(c) for c in costs]
    half = max(2, len(xs) // 2)
    x, y = xs[-half:], ys[-half:]
    mx, my = sum(x) / len(x), sum(y) / len(y)
    fit = sum((a - mx) * (b - my) for a, b in zip(x, y, strict=True)) / sum(
        (a - mx) ** 2 for a in x
    )
    local = [(ys[i + 1] - ys[i]) / (xs[i + 1] - xs[i]) for i in range(len(xs) - 1)]
    return dict(upper_half=fit, local=local)


def sweep(kind: str, sizes, fixed: int, repeats: int) -> list[dict]:
    """Time and memory of the forward pass at each horizon (``kind="horizon"``, batch
    ``fixed``) or batch (horizon ``fixed``)."""
    import jax

    rows = []
    for s in sizes:
        n, b = (s, fixed) if kind == "horizon" else (fixed, s)
        loop = _loop(n)
        keys = jax.random.split(jax.random.key(0), b)
        f, comp = h.compile_jax(_forward, loop, keys)
        sec = h.median(h.interleaved({"f": partial(f, loop, keys)}, repeats)["f"])
        rows.append(
            dict(
                kind=kind,
                n_steps=n,
                batch=b,
                seconds=sec,
                ns_per_run_step=1e9 * sec / (n * b),
                compile_s=comp,
                **_memory(f),
            )
        )
        h.log(
            f"[{kind}] n={n:6d} B={b:5d}: {sec * 1e3:8.2f} ms, "
            f"{rows[-1]['ns_per_run_step']:.0f} ns/run-step, "
            f"temp {rows[-1]['temp_bytes'] / 1e6:.1f} MB"
        )
    return rows


def grad_worker(n: int, batch: int, remat: bool | None) -> dict:
    """One gradient compile and run in this (fresh) process; ``remat=None``: forward only."""
    import jax

    loop = _loop(n, SMOOTHING)
    keys = jax.random.split(jax.random.key(0), batch)
    beta = loop.params.filter.forgetting_factor
    if remat is None:
        f, comp = h.compile_jax(_forward, loop, keys)
        rss0 = _reset_peak_rss()
        t0 = time.perf_counter()
        h.block(f(loop, keys))
        sec = time.perf_counter() - t0
        return dict(rss=_peak_rss_bytes() - rss0, seconds=sec, compile_s=comp, **_memory(f))
    f, comp = h.compile_jax(partial(jax.grad(_loss), remat=remat), beta, loop, keys)
    rss0 = _reset_peak_rss()
    t0 = time.perf_counter()
    val = float(h.block(f(beta, loop, keys)))
    sec = time.perf_counter() - t0
    return dict(rss=_peak_rss_bytes() - rss0, seconds=sec, compile_s=comp, grad=val, **_memory(f))


def worker(spec: dict):
    if spec.get("sweep"):
        rows = sweep(spec["sweep"], spec["sizes"], spec["fixed"], spec["repeats"])
        return dict(rows=rows, provenance=h.provenance(DTYPE))
    return grad_worker(spec["n"], spec["batch"], spec["remat"])


def main(argv=None) -> int:
    args = h.parse(h.parser(__doc__.splitlines()[0], "fewer, shorter horizons and batches"), argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    if args.quick:
        horizons, b_fixed = [500, 1000, 2000, 4000], 16
        batch_sizes, n_fixed = [1, 16, 256], 500
        grad_horizons, grad_batch = [500, 2000], 16
    else:
        horizons, b_fixed = [500, 1000, 2000, 4000, 8000, 16000], 64
        batch_sizes, n_fixed = [4**k for k in range(7)], 1000
        grad_horizons, grad_batch = [500, 1000, 2000, 4000, 8000], 64
    t0 = time.perf_counter()
    one_core = h.worker_env("one-core", 1)

    def run(spec, env=one_core):
        return h.run_worker("scaling", spec, env, pin=True)

    res = run(dict(sweep="horizon", sizes=horizons, fixed=b_fixed, repeats=args.repeats))
    prov, hz = res["provenance"], res["rows"]
    bt = run(dict(sweep="batch", sizes=batch_sizes, fixed=n_fixed, repeats=args.repeats))["rows"]
    h.log("== batch sweep with the scan compiled into one kernel (fused-loop)")
    bt_fused = run(
        dict(sweep="batch", sizes=batch_sizes, fixed=n_fixed, repeats=args.repeats),
        h.worker_env("fused-loop", 1),
    )["rows"]
    grads = []
    for n in grad_horizons:
        row = dict(n_steps=n, batch=grad_batch)
        for name, remat in (("forward", None), ("plain", False), ("remat", True)):
            row[name] = run(dict(n=n, batch=grad_batch, remat=remat))
        row["grads_equal"] = bool(
            abs(row["plain"]["grad"] - row["remat"]["grad"])
            <= 1e-4 * (1.0 + abs(row["plain"]["grad"]))
        )
        grads.append(row)
        h.log(
            f"[grad] n={n}: temp plain {row['plain']['temp_bytes'] / 1e6:.1f} MB, remat "
            f"{row['remat']['temp_bytes'] / 1e6:.1f} MB; peak RSS growth plain "
            f"{row['plain']['rss'] / 1e6:.0f} MB, remat {row['remat']['rss'] / 1e6:.0f} MB, "
            f"forward {row['forward']['rss'] / 1e6:.0f} MB; grad {row['plain']['grad']:.6g} "
            f"/ {row['remat']['grad']:.6g}"
        )
    per_step = {
        k: (grads[-1][k]["temp_bytes"] - grads[0][k]["temp_bytes"])
        / ((grad_horizons[-1] - grad_horizons[0]) * grad_batch)
        for k in ("plain", "remat")
    }
    payload = dict(
        benchmark="scaling",
        quick=args.quick,
        repeats=args.repeats,
        provenance=prov,
        horizon=hz,
        batch=bt,
        batch_fused_loop=bt_fused,
        slopes=dict(
            horizon=slopes(horizons, [r["seconds"] for r in hz]),
            batch=slopes(batch_sizes, [r["seconds"] for r in bt]),
            batch_fused_loop=slopes(batch_sizes, [r["seconds"] for r in bt_fused]),
            forward_memory=slopes(horizons, [max(r["temp_bytes"], 1) for r in hz]),
            grad={
                k: slopes(grad_horizons, [max(r[k]["temp_bytes"], 1) for r in grads])
                for k in ("plain", "remat")
            },
        ),
        forward_bytes_per_run_step=(hz[-1]["temp_bytes"] - hz[0]["temp_bytes"])
        / ((horizons[-1] - horizons[0]) * b_fixed),
        gradient=grads,
        gradient_bytes_per_run_step=per_step,
        wall_s=time.perf_counter() - t0,
    )
    h.write_outputs(args, "scaling", *report(payload))
    return 0


def report(payload: dict):
    """``(markdown, payload, figure)`` of a result."""
    hz, bt, bt_fused = payload["horizon"], payload["batch"], payload["batch_fused_loop"]
    grads, sl = payload["gradient"], payload["slopes"]
    horizons, b_fixed = [r["n_steps"] for r in hz], hz[0]["batch"]
    batch_sizes, n_fixed = [r["batch"] for r in bt], bt[0]["n_steps"]
    grad_horizons = [r["n_steps"] for r in grads]
    per_step_fwd, per_step = (
        payload["forward_bytes_per_run_step"],
        payload["gradient_bytes_per_run_step"],
    )

    def nonlinear(sizes, s):
        bad = [
            f"{sizes[i]}->{sizes[i + 1]}: {v:.2f}"
            for i, v in enumerate(s["local"])
            if not 0.8 <= v <= 1.2
        ]
        return ", ".join(bad) or "nowhere"

    t1 = h.markdown_table(
        ["steps/run", "batch", "time (ms)", "ns/run-step", "compile (s)", "temp memory (MB)"],
        [
            [
                r["n_steps"],
                r["batch"],
                r["seconds"] * 1e3,
                r["ns_per_run_step"],
                r["compile_s"],
                r["temp_bytes"] / 1e6,
            ]
            for r in hz + bt
        ],
    )
    t2 = h.markdown_table(
        [
            "steps/run",
            "batch",
            "fwd temp (MB)",
            "grad temp (MB)",
            "grad+remat temp (MB)",
            "fwd peak RSS growth (MB)",
            "grad peak RSS growth (MB)",
            "grad+remat peak RSS growth (MB)",
            "grad time (s)",
            "grad+remat time (s)",
            "grads equal",
        ],
        [
            [
                r["n_steps"],
                r["batch"],
                r["forward"]["temp_bytes"] / 1e6,
                r["plain"]["temp_bytes"] / 1e6,
                r["remat"]["temp_bytes"] / 1e6,
                r["forward"]["rss"] / 1e6,
                r["plain"]["rss"] / 1e6,
                r["remat"]["rss"] / 1e6,
                r["plain"]["seconds"],
                r["remat"]["seconds"],
                "yes" if r["grads_equal"] else "NO",
            ]
            for r in grads
        ],
    )
    mem = sl["forward_memory"]["upper_half"]
    if mem > 0.5 and per_step_fwd < 16:
        mem_note = (
            f" ({per_step_fwd:.1f} B per run-step: the scan's per-step inputs, the sample "
            "times and indices; the noise is drawn inside the scan)."
        )
    elif mem > 0.5:
        mem_note = (
            f" (grows with the horizon, {per_step_fwd:.0f} B per run-step: "
            "`rollout_metrics` holds per-step arrays of the whole run)."
        )
    else:
        mem_note = " (independent of the horizon)."
    md = "\n".join(
        [
            "# Scaling of the rollout",
            "",
            f"Machine: {h.machine_line(payload['provenance'])}. One XLA CPU device, {DTYPE}, "
            "every process pinned to one core.",
            "Times are medians of repeats (the load average is in the machine line).",
            "",
            "## Cost against horizon and batch",
            "",
            t1,
            "",
            f"- Horizon (B = {b_fixed}): log-log slope {sl['horizon']['upper_half']:.2f} over the "
            "upper half; not linear (local slope outside 0.8-1.2) at: "
            f"{nonlinear(horizons, sl['horizon'])}.",
            f"- Batch (n = {n_fixed}): log-log slope {sl['batch']['upper_half']:.2f} over the "
            f"upper half; not linear at: {nonlinear(batch_sizes, sl['batch'])} "
            "(below a few hundred runs a step costs a fixed per-iteration overhead, so cost "
            "grows slower than the batch).",
            f"- Batch, scan compiled into one kernel (`XLA_FLAGS={h.FUSED_LOOP_FLAG}`): slope "
            f"{sl['batch_fused_loop']['upper_half']:.2f}; not linear at: "
            f"{nonlinear(batch_sizes, sl['batch_fused_loop'])}; ns/run-step "
            + ", ".join(
                f"B={r['batch']}: {r['ns_per_run_step']:.0f} (default {d['ns_per_run_step']:.0f})"
                for r, d in zip(bt_fused, bt, strict=True)
            )
            + ".",
            f"- Forward temporary memory against horizon: slope {mem:.2f}{mem_note}",
            "",
            "## Gradient memory (d mean friction-estimate RMSE / d forgetting factor)",
            "",
            t2,
            "",
            "- Temporaries grow with the horizon with slope "
            f"{sl['grad']['plain']['upper_half']:.2f} without remat ({per_step['plain']:.0f} B "
            "per run-step) and "
            f"{sl['grad']['remat']['upper_half']:.2f} with remat ({per_step['remat']:.0f} B per "
            "run-step): rematerialisation keeps the carry per step instead of every "
            "intermediate. Peak RSS growth: the rise of the process's peak resident set during "
            "the call, after compilation (Linux `clear_refs`); it tracks the temporaries.",
        ]
    )
    fig, axs = h.pyplot().subplots(1, 3, figsize=(14, 4))
    axs[0].loglog(horizons, [r["seconds"] for r in hz], "o-", label=f"time, B = {b_fixed}")
    axs[0].loglog(
        horizons, [hz[0]["seconds"] * n / horizons[0] for n in horizons], "k:", label="linear"
    )
    axs[0].set(xlabel="steps per run", ylabel="s per call", title="cost vs horizon")
    axs[1].loglog(batch_sizes, [r["seconds"] for r in bt], "o-", label=f"time, n = {n_fixed}")
    axs[1].loglog(
        batch_sizes,
        [bt[-1]["seconds"] * b / batch_sizes[-1] for b in batch_sizes],
        "k:",
        label="linear",
    )
    axs[1].loglog(batch_sizes, [r["seconds"] for r in bt_fused], "s--", label="time, fused-loop")
    axs[1].set(xlabel="batch", ylabel="s per call", title="cost vs batch")
    for k, lab in (("plain", "grad"), ("remat", "grad, remat")):
        temp = [r[k]["temp_bytes"] for r in grads]
        axs[2].loglog(grad_horizons, temp, "o-", label=f"{lab}: temp")
        rss = [max(r[k]["rss"], 1) for r in grads]
        axs[2].loglog(grad_horizons, rss, "s--", label=f"{lab}: peak RSS growth")
    fwd = [r["forward"]["temp_bytes"] for r in grads]
    axs[2].loglog(grad_horizons, fwd, "^-", label="forward: temp")
    axs[2].set(xlabel="steps per run", ylabel="bytes", title="memory vs horizon")
    for ax in axs:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    return md, payload, fig


if __name__ == "__main__":
    sys.exit(main())
