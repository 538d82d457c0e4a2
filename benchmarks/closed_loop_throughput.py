"""Closed-loop throughput: run-steps/s of the jaxftc rollout against batch size and device
count, against a NumPy batched RK4 of the same loop and against python-control.

    python -m benchmarks.closed_loop_throughput [--quick] [--noise-stream S] [--repeats N]
        [--json FILE] [--out DIR]

One run-step is one sample (1 ms) of one closed-loop run: measurement with noise, LQR, NLGA
filter, compensation, one RK4 step of the plant with the input and pivot torque held.

- jaxftc: ``jax.vmap(jaxftc.rollout_metrics, in_axes=(None, 0))(loop, keys)``, compiled once
  per shape, on one XLA CPU device and with the keys sharded over all devices
  (``NamedSharding`` over a 1-D mesh). It draws its own noise: ``--noise-stream``
  (``LoopConfig.noise_stream``; default ``counter``, the stream the Monte Carlo draws from).
- NumPy: ``baselines.numpy_closed_loop``, the loop vectorised over the batch, one Python
  iteration per sample, drawing its noise with NumPy's PCG64. It does less than the rollout
  (only the NLGA compensator, no divergence checks): the comparison favours NumPy.
- python-control, one run (float64): ``baselines.python_control_discrete`` (one discrete-time
  ``control.nlsys``) and ``baselines.python_control_continuous`` (a continuous plant integrated
  by ``solve_ivp`` over each sample, timed with smooth friction, since an adaptive solver cannot
  step over ``sign(v)``).

Scenario: the default scenario with compensation from t = 0; the horizon is shortened per batch
so that every timing takes about as long. Cross-checks: NumPy and python-control (discrete)
against jaxftc on the same noise realisation; python-control (continuous) against jaxftc on a
noise-free scenario with smooth friction. Profile at the largest batch: the rollout's own noise
draw, XLA:CPU against NumPy per element for a few functions, kernels per iteration of the scan.

Each dtype and XLA mode (``harness.XLA_MODES``) runs in its own worker process with as many
XLA CPU devices as logical cores. Writes ``closed_loop_throughput.{md,json,png}`` under ``--out``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from functools import partial

from benchmarks import harness as h

SAMPLE_TIME = 1e-3
# Cross-check tolerances: max |difference| of each state component / (1 + max |component|).
# float32: rounding differences are ~1e-7, but where the cart velocity is within rounding of 0
# the two implementations can take the other branch of sign(v) once: a jump of
# (Fs or Fc) T / M ~ 4e-4 m/s in the velocity, which then decays.
TOL_SAME_DISCRETISATION = {"float64": 1e-9, "float32": 5e-3}
TOL_CONTINUOUS = 1e-7
DTYPES = ("float32", "float64")
PC_LABELS = {
    "discrete": "python-control, one discrete-time nlsys (RK4 inside)",
    "continuous": "python-control, continuous nlsys + solve_ivp per sample (ZOH)",
}


def batches(quick: bool) -> list[int]:
    return [1, 64, 1024] if quick else [4**k for k in range(7)]


def scenario(dtype: str, n_steps: int, **extra):
    import jaxftc

    over = {
        "simulation.duration": n_steps * SAMPLE_TIME,
        "compensator.switch_on": 0.0,
        "simulation.dtype": dtype,
    }
    return jaxftc.Scenario().with_overrides({**over, **extra})


def _numpy_run(c, batch: int, k: int):
    from benchmarks import baselines as bl

    ck = dataclasses.replace(c, n_steps=k)
    return bl.numpy_closed_loop(ck, batch, bl.noise_from_generator(ck, batch))


def _rel_err(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


def cross_check(dtype: str, quick: bool) -> dict:
    """Trajectories of the baselines against jaxftc's on the same realisation."""
    import jax
    import numpy as np

    import jaxftc
    from benchmarks import baselines as bl

    n, batch = (500, 4) if quick else (2000, 4)
    loop = jaxftc.build(scenario(dtype, n))
    keys = jax.random.split(jax.random.key(1), batch)
    traj, met = jax.jit(jax.vmap(jaxftc.rollout, in_axes=(None, 0)))(loop, keys)
    noise, torque = bl.realisation(traj)
    c = bl.loop_constants(loop)
    m_np, rec = bl.numpy_closed_loop(c, batch, bl.noise_from_arrays(noise, torque), record=True)
    state = np.asarray(traj.state)  # (batch, n, 4)
    state_np = np.transpose(rec["state"], (2, 0, 1))
    tol = TOL_SAME_DISCRETISATION[dtype]
    out = dict(dtype=dtype, n_steps=n, batch=batch, numpy_tolerance=tol)
    out["numpy_state_error"] = [_rel_err(state_np[..., i], state[..., i]) for i in range(4)]
    out["numpy_estimate_error"] = _rel_err(rec["friction_estimate"].T, traj.friction_estimate)
    out["numpy_metric_error"] = {
        k: _rel_err(v, getattr(met, k)) for k, v in m_np.items() if hasattr(met, k)
    }
    out["numpy_ok"] = bool(
        max(out["numpy_state_error"]) <= tol
        and out["numpy_estimate_error"] <= tol
        and max(out["numpy_metric_error"].values()) <= tol
    )
    if dtype != "float64":
        return out
    _, xs, fh = bl.python_control_discrete(c, noise[0], torque[0])
    err = [_rel_err(xs[:, i], state[0, :, i]) for i in range(4)]
    out["python_control_discrete_state_error"] = err
    out["python_control_discrete_estimate_error"] = _rel_err(fh, traj.friction_estimate[0])
    out["python_control_discrete_ok"] = bool(
        max(err) <= tol and out["python_control_discrete_estimate_error"] <= tol
    )
    # Noise-free with smooth friction, so that RK4 at 1 ms and an adaptive solver solve the
    # same ODE between samples and can agree closely.
    n_c = 300 if quick else 1000
    smooth = {
        "friction.smoothing": 1e-2,
        "noise.state_std": [0.0, 0.0, 0.0, 0.0],
        "disturbance.std": 0.0,
        "initial.state": [0.05, 0.0, 0.02, 0.0],
    }
    loop_s = jaxftc.build(scenario(dtype, n_c, **smooth))
    traj_s, _ = jax.jit(jaxftc.rollout)(loop_s, jax.random.key(0))
    _, xs, fh = bl.python_control_continuous(
        bl.loop_constants(loop_s), np.zeros((n_c, 4)), np.zeros(n_c)
    )
    ref = np.asarray(traj_s.state)
    err = [_rel_err(xs[:, i], ref[:, i]) for i in range(4)]
    out["python_control_continuous_n_steps"] = n_c
    out["python_control_continuous_state_error"] = err
    out["python_control_continuous_estimate_error"] = _rel_err(fh, traj_s.friction_estimate)
    out["python_control_continuous_tolerance"] = TOL_CONTINUOUS
    out["python_control_continuous_ok"] = bool(
        max(err) <= TOL_CONTINUOUS
        and out["python_control_continuous_estimate_error"] <= TOL_CONTINUOUS
    )
    return out


def profile(dtype: str, batch: int, n: int, compiled, repeats: int) -> dict:
    """Where a run-step's time goes at ``batch``: the noise draw, the transcendental functions
    (XLA:CPU against NumPy), and the kernels per iteration of the rollout's scan."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxftc.noise

    out = dict(batch=batch, n_steps=n, kernels_per_iteration=h.loop_body_ops(compiled.as_text()))

    # The per_step stream's draw (jaxftc.noise.step_normals, five float32 normals per sample
    # from fold_in(key, k)), against the same numbers from jax.random.normal in the scan.
    def draw_with(fn):
        def one(key):
            def step(acc, k):
                return acc + sum(fn(key, k)), None

            steps = jnp.arange(n, dtype=jnp.uint32)
            return jax.lax.scan(step, jnp.zeros((), jnp.float32), steps)[0]

        return jax.vmap(one)

    def jax_random(key, k):
        draw = jax.random.normal(jax.random.fold_in(key, k), (5,), jnp.float32)
        return tuple(draw[i] for i in range(5))

    keys = jax.random.split(jax.random.key(0), batch)
    f_fast, _ = h.compile_jax(draw_with(lambda key, k: jaxftc.noise.step_normals(key, k, 5)), keys)
    f_ref, _ = h.compile_jax(draw_with(jax_random), keys)
    rng = np.random.default_rng(0)
    np_dtype = np.dtype(dtype)

    def numpy_draw():
        for _ in range(n):
            rng.standard_normal((4, batch), dtype=np_dtype)
            rng.standard_normal(batch, dtype=np_dtype)

    t = h.interleaved(
        {"jax": partial(f_fast, keys), "jax_random": partial(f_ref, keys), "numpy": numpy_draw},
        repeats,
    )
    out["noise_ns_per_run_step"] = {k: 1e9 * h.median(v) / (n * batch) for k, v in t.items()}
    size = 1 << 20
    x = np.random.default_rng(1).uniform(-1.0, 1.0, size).astype(dtype)
    xj = jnp.asarray(x)
    elem = {}
    for name in ("sin", "cos", "exp", "tanh", "multiply"):
        jf = jax.jit(getattr(jnp, name) if name != "multiply" else lambda a: a * a)
        nf = getattr(np, name) if name != "multiply" else (lambda a: a * a)
        t = h.interleaved({"jax": partial(jf, xj), "numpy": partial(nf, x)}, repeats)
        elem[name] = {k: 1e9 * h.median(v) / size for k, v in t.items()}
    out["elementwise_ns_per_element"] = elem
    return out


def _python_control(rows, batched, one, budget: float, repeats: int) -> dict:
    """Both python-control constructions on one run, interleaved with jaxftc at B = 1."""
    import jax

    import jaxftc
    from benchmarks import baselines as bl

    dtype, n_max = "float64", 20000
    loop = jaxftc.build(scenario(dtype, n_max))
    traj, _ = jax.jit(jaxftc.rollout)(loop, jax.random.key(0))
    noise, torque = bl.realisation(traj)
    c = bl.loop_constants(loop)
    # An adaptive solver cannot step over sign(v): the continuous construction is timed with
    # smooth friction (tanh(v / 1e-2)); its cost per step hardly depends on that.
    c_smooth = bl.loop_constants(
        jaxftc.build(scenario(dtype, n_max, **{"friction.smoothing": 1e-2}))
    )

    def discrete(k):
        return bl.python_control_discrete(dataclasses.replace(c, n_steps=k), noise[:k], torque[:k])

    def continuous(k):
        cs = dataclasses.replace(c_smooth, n_steps=k)
        return bl.python_control_continuous(cs, noise[:k], torque[:k])

    n_d = h.calibrate(discrete, 200, 2 * budget, n_max)
    n_c = h.calibrate(continuous, 20, 2 * budget, n_max)
    b1 = next(r for r in rows if r["batch"] == 1)
    loop1 = jax.device_put(jaxftc.build(scenario(dtype, b1["n_steps"])), one)
    keys1 = jax.device_put(jax.random.split(jax.random.key(0), 1), one)
    f1, _ = h.compile_jax(batched, loop1, keys1)
    fns = {
        "jax_1": partial(f1, loop1, keys1),
        "discrete": partial(discrete, n_d),
        "continuous": partial(continuous, n_c),
    }
    times = h.interleaved(fns, max(3, repeats // 2))
    steps = {"jax_1": b1["n_steps"], "discrete": n_d, "continuous": n_c}
    rate = {k: steps[k] / h.median(v) for k, v in times.items()}
    h.log(f"[python-control] {rate}")
    return dict(n_steps=steps, rate=rate, times=times)


def worker(spec: dict) -> dict:
    """One dtype in this process's XLA mode: every batch, python-control, the cross-checks."""
    import jax

    dtype = spec["dtype"]
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import jaxftc
    from benchmarks import baselines as bl

    quick, repeats = spec["quick"], spec["repeats"]
    target = 2**19 if quick else 2**20
    budget = 0.15 if quick else 0.3
    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("batch",))
    one = jax.sharding.SingleDeviceSharding(devices[0])
    batched = jax.vmap(jaxftc.rollout_metrics, in_axes=(None, 0))
    rows, prof = [], None
    for batch in spec["batches"]:
        n = int(min(40000, max(256, target // batch)))
        loop = jaxftc.build(scenario(dtype, n)).with_config(noise_stream=spec["noise_stream"])
        keys = jax.random.split(jax.random.key(0), batch)
        loop1, keys1 = jax.device_put(loop, one), jax.device_put(keys, one)
        f1, compile1 = h.compile_jax(batched, loop1, keys1)
        fns = {"jax_1": partial(f1, loop1, keys1)}
        compile_n = None
        if len(devices) > 1 and batch % len(devices) == 0:
            loop_n = jax.device_put(loop, NamedSharding(mesh, PartitionSpec()))
            keys_n = jax.device_put(keys, NamedSharding(mesh, PartitionSpec("batch")))
            fn_, compile_n = h.compile_jax(batched, loop_n, keys_n)
            fns["jax_n"] = partial(fn_, loop_n, keys_n)
        c = bl.loop_constants(loop)
        n_np = h.calibrate(partial(_numpy_run, c, batch), 16, budget, n)
        fns["numpy"] = partial(_numpy_run, c, batch, n_np)
        times = h.interleaved(fns, repeats)
        rate, ratio = h.rates(
            times, {"jax_1": n * batch, "jax_n": n * batch, "numpy": n_np * batch}, "numpy"
        )
        rows.append(
            dict(
                dtype=dtype,
                batch=batch,
                n_steps=n,
                n_steps_numpy=n_np,
                rate_jax_1=rate["jax_1"],
                rate_jax_n=rate.get("jax_n"),
                rate_numpy=rate["numpy"],
                ratio_jax_1_numpy=ratio["jax_1"],
                ratio_jax_n_numpy=ratio.get("jax_n"),
                compile_s_1=compile1,
                compile_s_n=compile_n,
                times=times,
            )
        )
        h.log(
            f"[closed loop {dtype}] B={batch:5d} n={n:6d}: jaxftc {rate['jax_1'] / 1e6:7.3f} M/s"
            f" (all devices {(rate.get('jax_n') or float('nan')) / 1e6:7.3f}),"
            f" NumPy {rate['numpy'] / 1e6:7.3f} M/s, ratio {ratio['jax_1']:6.2f}"
        )
        if batch == max(spec["batches"]):
            prof = profile(dtype, batch, n, f1, repeats)
            prof["jaxftc_ns_per_run_step"] = 1e9 / rate["jax_1"]
            prof["numpy_ns_per_run_step"] = 1e9 / rate["numpy"]
    pc = _python_control(rows, batched, one, budget, repeats) if dtype == "float64" else None
    checks = cross_check(dtype, quick)
    h.log(f"[cross-check {dtype}] {checks}")
    return dict(
        rows=rows, profile=prof, python_control=pc, checks=checks, provenance=h.provenance(dtype)
    )


def main(argv=None) -> int:
    p = h.parser(__doc__.splitlines()[0], "batches 1, 64, 1024, shorter cross-checks")
    p.add_argument(
        "--noise-stream",
        choices=("per_step", "counter", "block"),
        default="counter",
        help="LoopConfig.noise_stream of the timed jaxftc rollouts (default counter: the Monte "
        "Carlo's stream)",
    )
    args = h.parse(p, argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    ncores = os.cpu_count() or 1
    t0 = time.perf_counter()
    results = {}
    for mode in h.XLA_MODES:
        for dtype in DTYPES:
            h.log(f"== closed loop {dtype}, XLA {mode}")
            spec = dict(
                dtype=dtype,
                batches=batches(args.quick),
                quick=args.quick,
                repeats=args.repeats,
                noise_stream=args.noise_stream,
            )
            res = h.run_worker(
                "closed_loop_throughput",
                spec,
                h.worker_env(mode, ncores),
                pin=mode in h.PINNED_MODES,
            )
            for r in res["rows"]:
                r["xla"] = mode
            results[dtype, mode] = res
    prov = results["float32", "default"]["provenance"]
    prov["load_average_end"] = os.getloadavg()
    prov["xla_modes"] = h.XLA_MODES
    payload = dict(
        benchmark="closed_loop_throughput",
        quick=args.quick,
        repeats=args.repeats,
        noise_stream=args.noise_stream,
        provenance=prov,
        rows=[r for res in results.values() for r in res["rows"]],
        python_control={m: results["float64", m]["python_control"] for m in h.XLA_MODES},
        checks={f"{d}/{m}": v["checks"] for (d, m), v in results.items()},
        profile={f"{d}/{m}": v["profile"] for (d, m), v in results.items()},
        wall_s=time.perf_counter() - t0,
    )
    h.write_outputs(args, "closed_loop_throughput", *report(payload))
    return 0


def _best(r: dict) -> float:
    return max(r["rate_jax_1"], r["rate_jax_n"] or 0.0)


def report(payload: dict):
    """``(markdown, payload, figure)`` of a result."""
    prov, rows, fmt = payload["provenance"], payload["rows"], h.fmt
    modes = list(dict.fromkeys(r["xla"] for r in rows))
    ndev = len(prov["devices"])

    def rows_of(dtype, mode):
        return [r for r in rows if r["dtype"] == dtype and r["xla"] == mode]

    pc_rows = []
    for mode in modes:
        pc = payload["python_control"][mode]
        top = max(rows_of("float64", mode), key=_best)
        for name, label in PC_LABELS.items():
            rate = pc["rate"][name]
            pc_rows.append(
                [
                    mode,
                    label,
                    pc["n_steps"][name],
                    rate,
                    pc["rate"]["jax_1"] / rate,
                    top["batch"],
                    _best(top) / rate,
                ]
            )
    table = h.markdown_table(
        [
            "XLA",
            "dtype",
            "batch",
            "steps/run",
            "jaxftc 1 dev (run-steps/s)",
            f"jaxftc {ndev} dev",
            "NumPy RK4",
            "jaxftc/NumPy",
            f"jaxftc {ndev} dev/NumPy",
            "compile (s)",
        ],
        [
            [
                r["xla"],
                r["dtype"],
                r["batch"],
                r["n_steps"],
                r["rate_jax_1"],
                r["rate_jax_n"] or float("nan"),
                r["rate_numpy"],
                r["ratio_jax_1_numpy"],
                r["ratio_jax_n_numpy"] or float("nan"),
                r["compile_s_1"],
            ]
            for r in rows
        ],
    )
    pc_table = h.markdown_table(
        [
            "XLA (jaxftc)",
            "one run, float64",
            "steps timed",
            "steps/s",
            "jaxftc B=1 / it",
            "best jaxftc batch",
            "jaxftc best / it",
        ],
        pc_rows,
    )

    def verdict(ok):
        return "within tolerance" if ok else "OUTSIDE tolerance"

    checks = []
    for mode in modes:
        for dtype in DTYPES:
            ch = payload["checks"][f"{dtype}/{mode}"]
            checks.append(
                f"- XLA {mode}, {dtype}, NumPy vs jaxftc ({ch['batch']} runs x {ch['n_steps']} "
                f"steps, same noise): max state error {fmt(max(ch['numpy_state_error']))}, "
                f"friction estimate {fmt(ch['numpy_estimate_error'])}, metrics "
                f"{fmt(max(ch['numpy_metric_error'].values()))} (relative to 1 + max |value|; "
                f"tolerance {ch['numpy_tolerance']:g}): {verdict(ch['numpy_ok'])}"
            )
        ch = payload["checks"][f"float64/{mode}"]
        checks.append(
            f"- XLA {mode}, float64, python-control discrete vs jaxftc (same noise): max state "
            f"error {fmt(max(ch['python_control_discrete_state_error']))}, friction estimate "
            f"{fmt(ch['python_control_discrete_estimate_error'])} (tolerance "
            f"{ch['numpy_tolerance']:g}): {verdict(ch['python_control_discrete_ok'])}"
        )
        checks.append(
            f"- XLA {mode}, float64, python-control continuous (solve_ivp RK45, rtol 1e-6, atol "
            f"1e-9) vs jaxftc (RK4, 1 ms), {ch['python_control_continuous_n_steps']} steps, no "
            f"noise, friction smoothing 1e-2: max state error "
            f"{fmt(max(ch['python_control_continuous_state_error']))}, friction estimate "
            f"{fmt(ch['python_control_continuous_estimate_error'])} (tolerance "
            f"{ch['python_control_continuous_tolerance']:g}): "
            f"{verdict(ch['python_control_continuous_ok'])}"
        )
    prof = []
    for mode in modes:
        for dtype in DTYPES:
            p = payload["profile"][f"{dtype}/{mode}"]
            el, noise = p["elementwise_ns_per_element"], p["noise_ns_per_run_step"]
            prof.append(
                f"- XLA {mode}, {dtype}, B = {p['batch']}: jaxftc "
                f"{p['jaxftc_ns_per_run_step']:.0f} ns per run-step, of which the noise draw "
                f"(threefry, 5 normals per sample) {noise['jax']:.0f} ns "
                f"({noise['jax_random']:.0f} ns with jax.random.normal in the scan); NumPy "
                f"{p['numpy_ns_per_run_step']:.0f} ns, of which its draw (PCG64) "
                f"{noise['numpy']:.0f} ns. Scan body: {p['kernels_per_iteration']['fusion']} "
                f"fusion kernels and {p['kernels_per_iteration']['copy']} copies per step. "
                "ns/element XLA vs NumPy: "
                + ", ".join(f"{k} {v['jax']:.2f} vs {v['numpy']:.2f}" for k, v in el.items())
            )
    for dtype in DTYPES:
        per_step = {
            m: {r["batch"]: 1e9 / r["rate_jax_1"] for r in rows_of(dtype, m)} for m in modes
        }
        prof.append(h.per_mode_line(f"{dtype}, ns per run-step (1 device)", per_step))
    md = "\n".join(
        [
            "# Closed-loop throughput (run-steps/s)",
            "",
            f"Machine: {h.machine_line(prov)}. Devices: {ndev} XLA CPU devices. jaxftc noise "
            f"stream: `{payload['noise_stream']}`.",
            "Ratios are medians of interleaved rounds (robust to load from other work; the load "
            "average is in the machine line).",
            "",
            table,
            "",
            h.modes_note(prov["xla_modes"])
            + " NumPy and python-control are timed in the same process as the jaxftc row they are "
            "compared with.",
            "",
            pc_table,
            "",
            "## Cross-checks",
            "",
            *checks,
            "",
            "## Profile",
            "",
            *prof,
        ]
    )
    fig, axs = h.pyplot().subplots(1, 2, figsize=(13, 4.5), sharey=True)
    for ax, dtype in zip(axs, DTYPES, strict=True):
        h.plot_modes(ax, rows, dtype, "jaxftc", ndev)
        rs = rows_of(dtype, "default")
        ax.plot(
            [r["batch"] for r in rs], [r["rate_numpy"] for r in rs], "^-", c="C1", label="NumPy RK4"
        )
        if dtype == "float64":
            pc = payload["python_control"]["default"]
            ax.plot([1], [pc["rate"]["discrete"]], "kx", ms=9, label="python-control discrete")
            ax.plot([1], [pc["rate"]["continuous"]], "k+", ms=11, label="python-control continuous")
        ax.set(xscale="log", yscale="log", xlabel="batch (runs)", title=f"closed loop, {dtype}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axs[0].set_ylabel("run-steps/s")
    return md, payload, fig


if __name__ == "__main__":
    sys.exit(main())
