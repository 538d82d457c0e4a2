"""Filter throughput: the NLGA adaptive filter over recorded streams, in filter-steps/s.

    python -m benchmarks.filter_throughput [--quick] [--repeats N] [--json FILE] [--out DIR]

One filter-step is one sample of one stream. The library's batch path
``jaxftc.adaptive_filter.run_batch`` (time-major ``(n_samples, batch)`` inputs) and
``jaxftc.adaptive_filter.run`` (a ``lax.scan``) batched with ``vmap`` over streams, each on one
CPU device and sharded over all of them, against ``baselines.numpy_filter_run`` (the same
discretisation vectorised over the batch with NumPy) and ``baselines.python_filter_run`` (a
per-sample loop on Python floats), on the same input in the same run, for batch sizes 1 to
65,536 in float32 and float64. The estimates of every implementation are checked equal to
NumPy's (tolerance per dtype, in the table).

The streams are what the filter sees in the closed loop: ``y``, ``M1``, ``M2`` of a jaxftc
rollout of the default scenario, plus independent measurement noise per stream.

Each dtype runs in its own worker process (x64 off for float32) with as many XLA CPU devices as
logical cores, once per XLA mode of ``harness.XLA_MODES`` and once more as ``huge-pages``
(``commands``' flags, and ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` so that glibc's malloc
backs large arrays with transparent huge pages: the 64 MiB streams and outputs here are
otherwise faulted in 4 KiB pages at every call). Writes ``filter_throughput.{md,json,png}``
under ``--out``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from functools import partial
from pathlib import Path

from benchmarks import harness as h

SAMPLE_TIME = 1e-3
TOLERANCE = {"float64": 1e-9, "float32": 2e-3}  # max |dF_hat| / (1 + max |F_hat|)
DTYPES = ("float32", "float64")
# glibc (>= 2.35) backs the memory its malloc maps with transparent huge pages (the kernel's THP
# mode must be `madvise` or `always`): a process setting, made when the process starts. Each
# call's fresh 64 MiB output is then faulted in 2 MiB pages instead of 4 KiB ones.
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
MODES = (*h.XLA_MODES, "huge-pages")
HUGE_PAGES_NOTE = (
    "`huge-pages`: `commands`' flags and `GLIBC_TUNABLES=" + HUGE_PAGES_TUNABLE + "` (glibc's "
    "malloc backs the memory it maps with transparent huge pages), a setting made when the "
    "process starts, for streams of tens of MB."
)


def mode_env(mode: str, devices: int) -> dict[str, str]:
    """The worker environment of one of :data:`MODES`."""
    if mode == "huge-pages":
        return h.worker_env("commands", devices, append={"GLIBC_TUNABLES": HUGE_PAGES_TUNABLE})
    return h.worker_env(mode, devices)


def huge_pages_in_use() -> dict:
    """This process's ``GLIBC_TUNABLES``, the kernel's THP mode and how much of its anonymous
    memory is in huge pages now (``anon_huge_pages_kib``; Linux only), as evidence of what a
    worker ran with."""
    out = {"glibc_tunables": os.environ.get("GLIBC_TUNABLES", "")}
    try:
        out["thp_enabled"] = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text().strip()
        for line in Path("/proc/self/smaps_rollup").read_text().splitlines():
            if line.startswith("AnonHugePages:"):
                out["anon_huge_pages_kib"] = int(line.split()[1])
    except OSError:  # not Linux, or no THP
        pass
    return out


def batches(quick: bool) -> list[int]:
    return [1, 256, 4096, 65536] if quick else [4**k for k in range(9)]


def _streams(dtype: str, n: int, batch: int, seed: int = 0):
    """``(y, m1, m2)`` of shape ``(n, batch)``: one closed-loop run, tiled in time, plus
    independent white noise on ``y`` per stream."""
    import numpy as np

    import jaxftc

    sc = jaxftc.Scenario().with_overrides(
        {"simulation.duration": 10.0, "compensator.switch_on": 0.0, "simulation.dtype": dtype}
    )
    traj, _ = jaxftc.simulate(sc)
    b = sc.nominal
    xm = np.asarray(traj.measured_state, np.float64)
    y0 = xm[:, 1] + b.pole_mass * b.pole_length * xm[:, 3] * np.cos(xm[:, 2]) / (
        b.cart_mass + b.pole_mass
    )
    m2_0 = np.asarray(traj.control, np.float64) / (b.cart_mass + b.pole_mass)
    idx = np.arange(n) % y0.shape[0]
    rng = np.random.default_rng(seed)
    y = (y0[idx, None] + 1e-3 * rng.standard_normal((n, batch))).astype(dtype)
    m1 = np.full((n, batch), 1.0 / (b.cart_mass + b.pole_mass), dtype)
    m2 = np.ascontiguousarray(np.broadcast_to(m2_0[idx, None].astype(dtype), (n, batch)))
    return y, m1, m2


def _prefix_run(run, params, streams, k: int):
    """``run`` on the first ``k`` samples of ``streams``."""
    return run(params, *(a[:k] for a in streams), SAMPLE_TIME)


def _unroll_profile(params, dtype: str, batch: int, n: int, one, repeats: int) -> dict:
    """Rates of the filter's scan with ``unroll`` 1, 2 and 4 at ``batch``."""
    import jax
    import jax.numpy as jnp

    from jaxftc import adaptive_filter as af

    y, m1, m2 = (jax.device_put(a, one) for a in _streams(dtype, n, batch))

    def run_unrolled(y, m1, m2, unroll):
        coeffs = af.discretize(params, jnp.asarray(SAMPLE_TIME, y.dtype))
        s0 = jax.tree.map(lambda a: jnp.broadcast_to(a, y.shape[1:]), af.init(params))

        def step(s, inp):
            return af.update(s, *inp, coeffs), af.friction_estimate(s)

        return jax.lax.scan(step, s0, (y, m1, m2), unroll=unroll)[1]

    fns = {}
    for u in (1, 2, 4):
        f, _ = h.compile_jax(partial(run_unrolled, unroll=u), y, m1, m2)
        fns[str(u)] = partial(f, y, m1, m2)
    return {k: n * batch / h.median(v) for k, v in h.interleaved(fns, repeats).items()}


def worker(spec: dict) -> dict:
    """One dtype in this process's XLA mode: every batch, and (``profile``) the unroll sweep."""
    import jax

    dtype = spec["dtype"]
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from benchmarks import baselines as bl
    from jaxftc import adaptive_filter as af

    quick, repeats = spec["quick"], spec["repeats"]
    target = 2**22 if quick else 2**24
    budget = 0.1 if quick else 0.2
    params = af.FilterParams(*(jnp.asarray(v, dtype) for v in (12.0, 8.8, 1.0, np.inf)))
    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("batch",))
    shard = NamedSharding(mesh, PartitionSpec(None, "batch"))
    one = jax.sharding.SingleDeviceSharding(devices[0])

    def vmapped(y, m1, m2):
        return jax.vmap(
            lambda a, b, c: af.run(params, a, b, c, SAMPLE_TIME)[0], in_axes=1, out_axes=1
        )(y, m1, m2)

    def sharded(y, m1, m2):
        spec = PartitionSpec(None, "batch")
        return jax.shard_map(
            vmapped, mesh=mesh, in_specs=(spec,) * 3, out_specs=spec, check_vma=False
        )(y, m1, m2)

    def fast(y, m1, m2):
        # The library's batch path; on batch-sharded inputs jit partitions it over the devices.
        return af.run_batch(params, y, m1, m2, SAMPLE_TIME)[0]

    rows, profile = [], {}
    for batch in spec["batches"]:
        n = int(min(2**20, max(256, target // batch)))
        y, m1, m2 = _streams(dtype, n, batch)
        args1 = [jax.device_put(a, one) for a in (y, m1, m2)]
        f1, compile1 = h.compile_jax(vmapped, *args1)
        ff1, compile_fast = h.compile_jax(fast, *args1)
        fns = {"jax_1": partial(f1, *args1), "fast_1": partial(ff1, *args1)}
        compile_n = None
        if len(devices) > 1 and batch % len(devices) == 0:
            args_n = [jax.device_put(a, shard) for a in (y, m1, m2)]
            fn_, compile_n = h.compile_jax(sharded, *args_n)
            ffn, _ = h.compile_jax(fast, *args_n)
            fns["jax_n"] = partial(fn_, *args_n)
            fns["fast_n"] = partial(ffn, *args_n)
        numpy_k = partial(_prefix_run, bl.numpy_filter_run, params, (y, m1, m2))
        n_np = h.calibrate(numpy_k, 32, budget, n)
        fns["numpy"] = partial(numpy_k, n_np)
        n_py = 0
        if batch == 1 and dtype == "float64":
            python_k = partial(
                _prefix_run, bl.python_filter_run, params, (y[:, 0], m1[:, 0], m2[:, 0])
            )
            n_py = h.calibrate(python_k, 256, budget, n)
            fns["python"] = partial(python_k, n_py)
        times = h.interleaved(fns, repeats)
        steps = {k: n * batch for k in ("jax_1", "jax_n", "fast_1", "fast_n")}
        rate, ratio = h.rates(times, {**steps, "numpy": n_np * batch, "python": n_py}, "numpy")
        # Equality of the estimates, on the samples every implementation ran.
        est = np.asarray(fns["jax_1"]())
        ref = numpy_k(n_np)
        scale = 1.0 + float(np.max(np.abs(est[:n_np])))
        err_np = float(np.max(np.abs(est[:n_np].astype(np.float64) - ref))) / scale
        err_py = err_shard = err_fast_shard = None
        if n_py:
            err_py = float(np.max(np.abs(est[:n_py, 0] - np.asarray(python_k(n_py))))) / scale
        if "jax_n" in fns:
            err_shard = float(np.max(np.abs(np.asarray(fns["jax_n"]()) - est)))
        fast_est = np.asarray(fns["fast_1"]())
        err_fast = float(np.max(np.abs(fast_est[:n_np].astype(np.float64) - ref))) / scale
        if "fast_n" in fns:
            err_fast_shard = float(np.max(np.abs(np.asarray(fns["fast_n"]()) - fast_est)))
        rows.append(
            dict(
                dtype=dtype,
                batch=batch,
                n_samples=n,
                n_samples_numpy=n_np,
                n_samples_python=n_py,
                rate_jax_1=rate["jax_1"],
                rate_jax_n=rate.get("jax_n"),
                rate_fast_1=rate["fast_1"],
                rate_fast_n=rate.get("fast_n"),
                rate_numpy=rate["numpy"],
                rate_python=rate.get("python"),
                ratio_jax_1_numpy=ratio["jax_1"],
                ratio_jax_n_numpy=ratio.get("jax_n"),
                ratio_fast_1_numpy=ratio["fast_1"],
                ratio_fast_n_numpy=ratio.get("fast_n"),
                compile_s_1=compile1,
                compile_s_n=compile_n,
                compile_s_fast=compile_fast,
                error_numpy=err_np,
                error_python=err_py,
                error_sharded=err_shard,
                error_fast_numpy=err_fast,
                error_fast_vmap=float(np.max(np.abs(fast_est - est))) / scale,
                error_fast_sharded=err_fast_shard,
                tolerance=TOLERANCE[dtype],
                equal=bool(
                    err_np <= TOLERANCE[dtype]
                    and err_fast <= TOLERANCE[dtype]
                    and (err_py is None or err_py <= 1e-12)
                    and (err_shard is None or err_shard == 0.0)
                    and (err_fast_shard is None or err_fast_shard == 0.0)
                ),
                times=times,
            )
        )
        h.log(
            f"[filter {dtype}] B={batch:6d} n={n:7d}: run_batch {rate['fast_1'] / 1e6:8.1f} M/s"
            f" (all devices {(rate.get('fast_n') or float('nan')) / 1e6:8.1f}),"
            f" vmap(run) {rate['jax_1'] / 1e6:8.1f} M/s"
            f" (all devices {(rate.get('jax_n') or float('nan')) / 1e6:8.1f}),"
            f" NumPy {rate['numpy'] / 1e6:7.2f} M/s, ratio {ratio['fast_1']:6.1f},"
            f" err {err_fast:.1e} (vmap(run) {err_np:.1e})"
        )
        if batch == max(spec["batches"]) or batch == 1:
            for prefix, compiled in (("", f1), ("fast_", ff1)):
                ops = h.loop_body_ops(compiled.as_text())
                profile[f"{prefix}fusions_per_iteration_B{batch}"] = ops["fusion"]
                profile[f"{prefix}copies_per_iteration_B{batch}"] = ops["copy"]
        del y, m1, m2, args1, fns
    profile["huge_pages"] = huge_pages_in_use()
    if spec["profile"]:
        best = max(rows, key=lambda r: r["rate_jax_1"])
        profile["scan_iteration_ns_B1"] = next(
            (1e9 / r["rate_jax_1"] for r in rows if r["batch"] == 1), None
        )
        profile["best_batch_1_device"] = b = best["batch"]
        n = int(min(2**20, max(256, target // b)))
        profile["unroll_rate_at_best_batch"] = _unroll_profile(params, dtype, b, n, one, repeats)
    return dict(rows=rows, profile=profile, provenance=h.provenance(dtype))


def main(argv=None) -> int:
    p = h.parser(__doc__.splitlines()[0], "batches 1, 256, 4096, 65536 over shorter streams")
    args = h.parse(p, argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    ncores = os.cpu_count() or 1
    results = {}
    t0 = time.perf_counter()
    for mode in MODES:
        for dtype in DTYPES:
            h.log(f"== filter {dtype}, XLA {mode}")
            spec = dict(
                dtype=dtype,
                batches=batches(args.quick),
                quick=args.quick,
                repeats=args.repeats,
                profile=mode == "default",
            )
            res = h.run_worker(
                "filter_throughput", spec, mode_env(mode, ncores), pin=mode in h.PINNED_MODES
            )
            for r in res["rows"]:
                r["xla"] = mode
            results[dtype, mode] = res
    prov = results["float32", "default"]["provenance"]
    prov["load_average_end"] = os.getloadavg()
    prov["xla_modes"] = h.XLA_MODES
    rows = [r for res in results.values() for r in res["rows"]]
    payload = dict(
        benchmark="filter_throughput",
        quick=args.quick,
        repeats=args.repeats,
        provenance=prov,
        rows=rows,
        profile={f"{d}/{m}": v["profile"] for (d, m), v in results.items()},
        estimates_equal=all(r["equal"] for r in rows),
        wall_s=time.perf_counter() - t0,
    )
    h.write_outputs(args, "filter_throughput", *report(payload))
    return 0


def _best(r: dict) -> float:
    """The library's fast path (``run_batch``) at its better device count."""
    return max(r["rate_fast_1"], r["rate_fast_n"] or 0.0)


def report(payload: dict):
    """``(markdown, payload, figure)`` of a result."""
    prov, rows = payload["provenance"], payload["rows"]
    modes = list(dict.fromkeys(r["xla"] for r in rows))
    ndev = len(prov["devices"])

    def rows_of(dtype, mode):
        return [r for r in rows if r["dtype"] == dtype and r["xla"] == mode]

    def where(r):
        n = ndev if (r["rate_fast_n"] or 0.0) > r["rate_fast_1"] else 1
        return f"at B = {r['batch']}, {n} device{'s' if n > 1 else ''}"

    head = max((r for r in rows if r["dtype"] == "float32"), key=_best)
    mode = head["xla"]
    flags = prov["xla_modes"]["commands" if mode == "huge-pages" else mode]
    setting = {
        "one-core": " (worker pinned to one core)",
        "huge-pages": f", `GLIBC_TUNABLES={HUGE_PAGES_TUNABLE}`",
    }
    headline = (
        f"Fastest in float32: {_best(head) / 1e6:.0f} M filter-steps/s, "
        f"`jaxftc.adaptive_filter.run_batch` on time-major `(n_samples, batch)` inputs, "
        f"{where(head)}, XLA mode `{mode}`{setting.get(mode, '')}, `XLA_FLAGS={flags}`; "
        f"vmap(run) in the same run: "
        f"{max(head['rate_jax_1'], head['rate_jax_n'] or 0.0) / 1e6:.0f} M/s."
    )
    table = h.markdown_table(
        [
            "XLA",
            "dtype",
            "batch",
            "samples",
            "run_batch 1 dev (M/s)",
            f"run_batch {ndev} dev (M/s)",
            "vmap(run) 1 dev (M/s)",
            f"vmap(run) {ndev} dev (M/s)",
            "NumPy (M/s)",
            "Python (M/s)",
            "run_batch/NumPy",
            f"run_batch {ndev} dev/NumPy",
            "vmap(run)/NumPy",
            "compile run_batch (s)",
            "run_batch max rel. err vs NumPy",
            "vmap(run) max rel. err vs NumPy",
        ],
        [
            [
                r["xla"],
                r["dtype"],
                r["batch"],
                r["n_samples"],
                r["rate_fast_1"] / 1e6,
                (r["rate_fast_n"] or float("nan")) / 1e6,
                r["rate_jax_1"] / 1e6,
                (r["rate_jax_n"] or float("nan")) / 1e6,
                r["rate_numpy"] / 1e6,
                (r["rate_python"] or float("nan")) / 1e6,
                r["ratio_fast_1_numpy"],
                r["ratio_fast_n_numpy"] or float("nan"),
                r["ratio_jax_1_numpy"],
                r["compile_s_fast"],
                r["error_fast_numpy"],
                r["error_numpy"],
            ]
            for r in rows
        ],
    )
    prof = []
    for dtype in DTYPES:
        p = payload["profile"][f"{dtype}/default"]
        unroll = ", ".join(
            f"unroll={k}: {v / 1e6:.0f} M/s" for k, v in p["unroll_rate_at_best_batch"].items()
        )
        prof.append(
            f"- {dtype}, default XLA: one scan iteration at B = 1 costs "
            f"{h.fmt(p['scan_iteration_ns_B1'])} ns; {p.get('fusions_per_iteration_B1')} fusion "
            f"kernels and {p.get('copies_per_iteration_B1')} buffer copies per iteration; best "
            f"single-device batch {p['best_batch_1_device']}: {unroll}; run_batch: "
            f"{p.get('fast_fusions_per_iteration_B1')} fusions and "
            f"{p.get('fast_copies_per_iteration_B1')} copies per iteration"
        )
    for dtype in DTYPES:
        per_iter = {
            m: {r["batch"]: 1e9 * r["batch"] / r["rate_fast_1"] for r in rows_of(dtype, m)}
            for m in modes
        }
        prof.append(
            h.per_mode_line(f"{dtype}, ns per run_batch loop iteration (1 device)", per_iter)
        )
    for dtype in DTYPES:
        pages = {m: payload["profile"][f"{dtype}/{m}"].get("huge_pages", {}) for m in modes}
        prof.append(
            f"- {dtype}, anonymous memory in transparent huge pages at the worker's end "
            "(`AnonHugePages`, MiB): "
            + ", ".join(
                f"{m} {h.fmt(pages[m].get('anon_huge_pages_kib', float('nan')) / 1024)}"
                for m in modes
            )
            + f"; kernel THP mode `{pages[modes[0]].get('thp_enabled', '?')}`"
        )
    md = "\n".join(
        [
            "# Filter throughput (filter-steps/s)",
            "",
            f"Machine: {h.machine_line(prov)}. Devices: {ndev} XLA CPU devices.",
            "Ratios are medians of interleaved rounds (robust to load from other work; the load "
            "average is in the machine line).",
            "",
            headline,
            "",
            table,
            "",
            "run_batch: `jaxftc.adaptive_filter.run_batch` (the library's batch path: a loop over "
            "time on time-major `(n_samples, batch)` arrays, each step one `(batch,)` vector, a "
            "five-value loop state, the first sample run on its own, `(1 - exp(-z))/z` without "
            f"`expm1`); {ndev} dev: the same call under `jit` on inputs whose batch axis is "
            "sharded over the devices (`NamedSharding`), which XLA partitions with no "
            "communication. vmap(run): `vmap` of `jaxftc.adaptive_filter.run` over the streams; "
            f"{ndev} dev: sharded with `shard_map`. NumPy: "
            "`baselines.numpy_filter_run`, vectorised over the batch, one core. Python: per-sample "
            "loop on floats (float64), B = 1. "
            + h.modes_note(prov["xla_modes"])
            + " "
            + HUGE_PAGES_NOTE,
            "",
            f"Estimates of vmap(run) and run_batch equal to NumPy's (and the Python loop's, 1e-12) "
            f"within tolerance {TOLERANCE}, sharded equal to one device bit for bit: "
            f"{'yes' if payload['estimates_equal'] else 'NO'}.",
            "",
            "## Profile",
            "",
            *prof,
        ]
    )
    fig, axs = h.pyplot().subplots(1, 2, figsize=(13, 4.5), sharey=True)
    for ax, dtype in zip(axs, DTYPES, strict=True):
        h.plot_modes(ax, rows, dtype, "vmap(run)", ndev)
        h.plot_modes(ax, rows, dtype, "run_batch", ndev, "rate_fast", "DP", ("C3", "C4"))
        rs = rows_of(dtype, "default")
        ax.plot(
            [r["batch"] for r in rs], [r["rate_numpy"] for r in rs], "^-", c="C1", label="NumPy"
        )
        py = [(r["batch"], r["rate_python"]) for r in rs if r["rate_python"]]
        if py:
            ax.plot(*zip(*py, strict=True), "kx", ms=9, label="pure Python")
        ax.set(xscale="log", yscale="log", xlabel="batch (streams)", title=f"filter, {dtype}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axs[0].set_ylabel("filter-steps/s")
    return md, payload, fig


if __name__ == "__main__":
    sys.exit(main())
