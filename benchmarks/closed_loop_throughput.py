"""Closed-loop throughput: run-steps/s of the full jaxftc rollout against batch size and device
count, against a NumPy batched RK4 of the same loop and against python-control.

    python benchmarks/closed_loop_throughput.py [--quick] [--noise-stream S] [--json FILE]
        [--out DIR]

One run-step is one sample (1 ms) of one closed-loop run: measurement with noise, LQR, NLGA
filter, compensation, one RK4 step of the plant with the input and pivot torque held.

- jaxftc: ``jax.vmap(jaxftc.rollout_metrics, in_axes=(None, 0))(loop, keys)``, compiled once
  per shape; on one XLA CPU device, and with the keys sharded over all devices
  (``NamedSharding`` over a 1-D mesh). It draws its own noise inside: ``--noise-stream``
  (``LoopConfig.noise_stream``, default ``counter``: the cheaper counter-based stream of
  ``jaxftc.noise``, the one the Monte Carlo draws from; ``per_step``: threefry, bit-identical
  to ``jax.random.normal``).
- NumPy: ``baselines.numpy_closed_loop``, the loop from docs/model.md vectorised over the batch, one
  Python iteration per sample, drawing its noise with NumPy's PCG64 (the same count of normals).
  It does less than the rollout (only the NLGA compensator, no divergence checks): the
  comparison favours NumPy.
- python-control, one run (float64): ``baselines.python_control_discrete`` (the sampled-data loop
  as one discrete-time ``control.nlsys``, one ``input_output_response`` call) and
  ``baselines.python_control_continuous`` (continuous plant ``nlsys`` integrated by
  ``solve_ivp`` over each sample with the input held, the controller and filter in between;
  timed with smooth friction, since an adaptive solver cannot step over ``sign(v)``).

Scenario: the default (paper) scenario with compensation from t = 0; the horizon is shortened
per batch size so that every timing takes about the same time. Trajectories are cross-checked:
NumPy and python-control (discrete) against jaxftc on the same noise realisation; python-control
(continuous) against jaxftc on a noise-free scenario with smooth friction, where a fixed-step
RK4 and an adaptive solver can agree to a stated tolerance.

Each dtype runs in its own interpreter with as many XLA CPU devices as logical cores. Writes
``closed_loop_throughput.{md,json,png}`` under ``--out``. Goal lines, per XLA mode: the rollout
at least 5x the NumPy loop at every batch in both dtypes (issue 5; issue 12 keeps it for
float64) and at least 10x in float32 (issue 12); at least 1000x python-control per step.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as cm  # noqa: E402

GOAL_NUMPY = 5.0  # issue 5, both dtypes; issue 12 keeps it for float64
GOAL_NUMPY_FLOAT32 = 10.0  # issue 12: float32, every batch
GOAL_PYTHON_CONTROL = 1000.0
SAMPLE_TIME = 1e-3
# Cross-check tolerances: max |difference| of each state component / (1 + max |component|).
# float32: rounding differences are ~1e-7, but where the cart velocity is within rounding of 0
# the two implementations can take the other branch of sign(v) once: a jump of
# (Fs or Fc) T / M ~ 4e-4 m/s in the velocity, which then decays.
TOL_SAME_DISCRETISATION = {"float64": 1e-9, "float32": 5e-3}
TOL_CONTINUOUS = 1e-7


def batches(quick: bool) -> list[int]:
    return [1, 64, 1024] if quick else [4**k for k in range(7)]


def scenario(dtype: str, n_steps: int, **extra):
    import jaxftc

    over = {
        "simulation.duration": n_steps * SAMPLE_TIME,
        "compensator.switch_on": 0.0,
        "simulation.dtype": dtype,
    }
    over.update(extra)
    return jaxftc.Scenario().with_overrides(over)


def _numpy_run(c, batch: int, k: int):
    import baselines as bl

    ck = dataclasses.replace(c, n_steps=k)
    return bl.numpy_closed_loop(ck, batch, bl.noise_from_generator(ck, batch))


def _rel_err(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


def cross_check(dtype: str, quick: bool) -> dict:
    """Trajectories of the baselines against jaxftc's (same realisation)."""
    import baselines as bl
    import jax
    import numpy as np

    import jaxftc

    n, batch = (500, 4) if quick else (2000, 4)
    loop = jaxftc.build(scenario(dtype, n))
    keys = jax.random.split(jax.random.key(1), batch)
    traj, met = jax.jit(jax.vmap(jaxftc.rollout, in_axes=(None, 0)))(loop, keys)
    noise, torque = bl.realisation(traj)
    c = bl.loop_constants(loop)
    m_np, rec = bl.numpy_closed_loop(c, batch, bl.noise_from_arrays(noise, torque), record=True)
    state = np.asarray(traj.state)  # (batch, n, 4)
    out = dict(dtype=dtype, n_steps=n, batch=batch)
    state_np = np.transpose(rec["state"], (2, 0, 1))
    out["numpy_state_error"] = [_rel_err(state_np[..., i], state[..., i]) for i in range(4)]
    out["numpy_estimate_error"] = _rel_err(rec["friction_estimate"].T, traj.friction_estimate)
    out["numpy_metric_error"] = {
        k: _rel_err(v, getattr(met, k)) for k, v in m_np.items() if hasattr(met, k)
    }
    tol = TOL_SAME_DISCRETISATION[dtype]
    out["numpy_tolerance"] = tol
    out["numpy_ok"] = bool(
        max(out["numpy_state_error"]) <= tol
        and out["numpy_estimate_error"] <= tol
        and max(out["numpy_metric_error"].values()) <= tol
    )
    if dtype != "float64":
        return out
    _, xs, fh = bl.python_control_discrete(c, noise[0], torque[0])
    out["python_control_discrete_state_error"] = [
        _rel_err(xs[:, i], state[0, :, i]) for i in range(4)
    ]
    out["python_control_discrete_estimate_error"] = _rel_err(fh, traj.friction_estimate[0])
    out["python_control_discrete_ok"] = bool(
        max(out["python_control_discrete_state_error"]) <= tol
        and out["python_control_discrete_estimate_error"] <= tol
    )
    # Continuous plant: noise-free, smooth friction, so that RK4 at 1 ms and an adaptive solver
    # solve the same ODE between samples and can agree closely.
    n_c = 300 if quick else 1000
    smooth = {
        "friction.smoothing": 1e-2,
        "noise.state_std": [0.0, 0.0, 0.0, 0.0],
        "disturbance.std": 0.0,
        "initial.state": [0.05, 0.0, 0.02, 0.0],
    }
    loop_s = jaxftc.build(scenario(dtype, n_c, **smooth))
    traj_s, _ = jax.jit(jaxftc.rollout)(loop_s, jax.random.key(0))
    c_s = bl.loop_constants(loop_s)
    z = np.zeros((n_c, 4))
    _, xs, fh = bl.python_control_continuous(c_s, z, np.zeros(n_c))
    ref = np.asarray(traj_s.state)
    out["python_control_continuous_n_steps"] = n_c
    out["python_control_continuous_state_error"] = [_rel_err(xs[:, i], ref[:, i]) for i in range(4)]
    out["python_control_continuous_estimate_error"] = _rel_err(fh, traj_s.friction_estimate)
    out["python_control_continuous_tolerance"] = TOL_CONTINUOUS
    out["python_control_continuous_ok"] = bool(
        max(out["python_control_continuous_state_error"]) <= TOL_CONTINUOUS
        and out["python_control_continuous_estimate_error"] <= TOL_CONTINUOUS
    )
    return out


def profile(dtype: str, batch: int, n: int, loop, compiled, repeats: int) -> dict:
    """Where a run-step's time goes at ``batch``: the noise draw, the transcendental functions
    (XLA CPU against NumPy), and the kernels per iteration of the rollout's scan."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxftc.noise

    out = dict(batch=batch, n_steps=n, kernels_per_iteration=cm.loop_body_ops(compiled.as_text()))

    # The rollout's own per-sample draw (jaxftc.noise.step_normals, five float32 normals per
    # sample from fold_in(key, k)), against the same numbers from jax.random.normal in the scan.
    def draw_with(fn):
        def one(key):
            def step(acc, k):
                return acc + sum(fn(key, k)), None

            return jax.lax.scan(step, jnp.zeros((), jnp.float32), jnp.arange(n, dtype=jnp.uint32))[
                0
            ]

        return jax.vmap(one)

    def jax_random(key, k):
        draw = jax.random.normal(jax.random.fold_in(key, k), (5,), jnp.float32)
        return tuple(draw[i] for i in range(5))

    keys = jax.random.split(jax.random.key(0), batch)
    f_fast, _ = cm.compile_jax(draw_with(lambda key, k: jaxftc.noise.step_normals(key, k, 5)), keys)
    f_ref, _ = cm.compile_jax(draw_with(jax_random), keys)
    rng = np.random.default_rng(0)
    np_dtype = np.dtype(dtype)

    def numpy_draw():
        for _ in range(n):
            rng.standard_normal((4, batch), dtype=np_dtype)
            rng.standard_normal(batch, dtype=np_dtype)

    t = cm.interleaved(
        {"jax": partial(f_fast, keys), "jax_random": partial(f_ref, keys), "numpy": numpy_draw},
        repeats,
    )
    out["noise_ns_per_run_step"] = {k: 1e9 * cm.median(v) / (n * batch) for k, v in t.items()}

    size = 1 << 20
    x = np.random.default_rng(1).uniform(-1.0, 1.0, size).astype(dtype)
    xj = jnp.asarray(x)
    elem = {}
    for name in ("sin", "cos", "exp", "tanh", "multiply"):
        jf = jax.jit(getattr(jnp, name) if name != "multiply" else lambda a: a * a)
        nf = getattr(np, name) if name != "multiply" else (lambda a: a * a)
        t = cm.interleaved({"jax": partial(jf, xj), "numpy": partial(nf, x)}, repeats)
        elem[name] = {k: 1e9 * cm.median(v) / size for k, v in t.items()}
    out["elementwise_ns_per_element"] = elem
    return out


def worker(spec: dict) -> dict:
    dtype = spec["dtype"]
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import baselines as bl
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import jaxftc

    quick, repeats = spec["quick"], spec["repeats"]
    target = 2**19 if quick else 2**20
    budget = 0.15 if quick else 0.3
    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("batch",))
    one = jax.sharding.SingleDeviceSharding(devices[0])
    batched = jax.vmap(jaxftc.rollout_metrics, in_axes=(None, 0))

    rows = []
    prof = None
    for batch in spec["batches"]:
        n = int(min(40000, max(256, target // batch)))
        loop = jaxftc.build(scenario(dtype, n)).with_config(noise_stream=spec["noise_stream"])
        keys = jax.random.split(jax.random.key(0), batch)
        loop1, keys1 = jax.device_put(loop, one), jax.device_put(keys, one)
        f1, compile1 = cm.compile_jax(batched, loop1, keys1)
        fns = {"jax_1": partial(f1, loop1, keys1)}
        compile_n = None
        if len(devices) > 1 and batch % len(devices) == 0:
            loop_n = jax.device_put(loop, NamedSharding(mesh, PartitionSpec()))
            keys_n = jax.device_put(keys, NamedSharding(mesh, PartitionSpec("batch")))
            fn_, compile_n = cm.compile_jax(batched, loop_n, keys_n)
            fns["jax_n"] = partial(fn_, loop_n, keys_n)
        c = bl.loop_constants(loop)
        n_np = cm.calibrate(partial(_numpy_run, c, batch), 16, budget, n)
        fns["numpy"] = partial(_numpy_run, c, batch, n_np)
        times = cm.interleaved(fns, repeats)
        steps = {"jax_1": n * batch, "jax_n": n * batch, "numpy": n_np * batch}
        per_round = {k: [steps[k] / t for t in v] for k, v in times.items()}
        rate = {k: cm.median(v) for k, v in per_round.items()}
        ratio = {
            k: cm.median([a / b for a, b in zip(per_round[k], per_round["numpy"], strict=True)])
            for k in ("jax_1", "jax_n")
            if k in per_round
        }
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
        cm.log(
            f"[closed loop {dtype}] B={batch:5d} n={n:6d}: jaxftc {rate['jax_1'] / 1e6:7.3f} M/s"
            f" (all devices {(rate.get('jax_n') or float('nan')) / 1e6:7.3f}),"
            f" NumPy {rate['numpy'] / 1e6:7.3f} M/s, ratio {ratio['jax_1']:6.2f}"
        )
        if batch == max(spec["batches"]):
            prof = profile(dtype, batch, n, loop1, f1, repeats)
            prof["jaxftc_ns_per_run_step"] = 1e9 / rate["jax_1"]
            prof["numpy_ns_per_run_step"] = 1e9 / rate["numpy"]

    pc = None
    if dtype == "float64":
        # python-control: one run, against jaxftc at B = 1 on the same machine in the same run.
        n_max = 20000
        loop = jaxftc.build(scenario(dtype, n_max))
        traj, _ = jax.jit(jaxftc.rollout)(loop, jax.random.key(0))
        noise, torque = bl.realisation(traj)
        c = bl.loop_constants(loop)
        # An adaptive solver cannot step over sign(v): the continuous construction is timed
        # with smooth friction (tanh(v / 1e-2)); its cost per step hardly depends on that.
        c_smooth = bl.loop_constants(
            jaxftc.build(scenario(dtype, n_max, **{"friction.smoothing": 1e-2}))
        )

        def discrete(k):
            return bl.python_control_discrete(
                dataclasses.replace(c, n_steps=k), noise[:k], torque[:k]
            )

        def continuous(k):
            return bl.python_control_continuous(
                dataclasses.replace(c_smooth, n_steps=k), noise[:k], torque[:k]
            )

        n_d = cm.calibrate(discrete, 200, 2 * budget, n_max)
        n_c = cm.calibrate(continuous, 20, 2 * budget, n_max)
        b1 = next(r for r in rows if r["batch"] == 1)
        loop1 = jax.device_put(jaxftc.build(scenario(dtype, b1["n_steps"])), one)
        keys1 = jax.device_put(jax.random.split(jax.random.key(0), 1), one)
        f1, _ = cm.compile_jax(batched, loop1, keys1)
        times = cm.interleaved(
            {
                "jax_1": partial(f1, loop1, keys1),
                "discrete": partial(discrete, n_d),
                "continuous": partial(continuous, n_c),
            },
            max(3, repeats // 2),
        )
        steps = {"jax_1": b1["n_steps"], "discrete": n_d, "continuous": n_c}
        pc = dict(
            n_steps={k: v for k, v in steps.items()},
            rate={k: steps[k] / cm.median(v) for k, v in times.items()},
            times=times,
        )
        cm.log(f"[python-control] {pc['rate']}")
    checks = cross_check(dtype, quick)
    cm.log(f"[cross-check {dtype}] {checks}")
    return dict(
        rows=rows, profile=prof, python_control=pc, checks=checks, provenance=cm.provenance(dtype)
    )


MODES = tuple(cm.XLA_MODES)


def main(argv=None) -> int:
    p = cm.parser(__doc__.splitlines()[0])
    p.add_argument(
        "--noise-stream",
        choices=("per_step", "counter", "block"),
        default="counter",
        help="LoopConfig.noise_stream of the timed jaxftc rollouts (default counter: the Monte "
        "Carlo's stream)",
    )
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    repeats = args.repeats or (3 if args.quick else 5)
    ncores = os.cpu_count() or 1
    t0 = time.perf_counter()
    results = {}
    for mode in MODES:
        for dtype in ("float32", "float64"):
            spec = dict(
                dtype=dtype,
                batches=batches(args.quick),
                quick=args.quick,
                repeats=repeats,
                noise_stream=args.noise_stream,
            )
            cm.log(f"== closed loop {dtype}, XLA {mode}")
            res = cm.run_worker(
                Path(__file__), spec, cm.xla_env(mode, ncores), pin=mode in cm.PINNED_MODES
            )
            for r in res["rows"]:
                r["xla"] = mode
            results[dtype, mode] = res
    prov = results["float32", "default"]["provenance"]
    prov["load_average_end"] = os.getloadavg()
    prov["xla_modes"] = cm.XLA_MODES
    ndev = len(prov["devices"])
    rows = [r for res in results.values() for r in res["rows"]]

    def best(r):
        return max(r["rate_jax_1"], r["rate_jax_n"] or 0.0)

    goals = []
    for mode in MODES:
        for dtype in ("float32", "float64"):
            issues = "issue 5" if dtype == "float32" else "issues 5 and 12"
            goals.append(
                cm.ratio_goal(
                    f"{dtype} rollout / NumPy batched RK4 at equal batch ({issues})",
                    results[dtype, mode]["rows"],
                    GOAL_NUMPY,
                    mode,
                )
            )
            if dtype == "float32":
                goals.append(
                    cm.ratio_goal(
                        "float32 rollout / NumPy batched RK4 at equal batch (issue 12)",
                        results[dtype, mode]["rows"],
                        GOAL_NUMPY_FLOAT32,
                        mode,
                    )
                )
    labels = {
        "discrete": "python-control, one discrete-time nlsys (RK4 inside)",
        "continuous": "python-control, continuous nlsys + solve_ivp per sample (ZOH)",
    }
    pc_rows = []
    for mode in MODES:
        pc = results["float64", mode]["python_control"]
        top = max(results["float64", mode]["rows"], key=best)
        for name, label in labels.items():
            rate = pc["rate"][name]
            pc_rows.append(
                [
                    mode,
                    label,
                    pc["n_steps"][name],
                    rate,
                    pc["rate"]["jax_1"] / rate,
                    top["batch"],
                    best(top) / rate,
                ]
            )
            goals.append(
                cm.goal(
                    f"float64 jaxftc (best batch) / {label} per simulated step (XLA {mode})",
                    best(top) / rate,
                    GOAL_PYTHON_CONTROL,
                    "x",
                    f"(jaxftc at B = {top['batch']}; B = 1 alone: "
                    f"{pc['rate']['jax_1'] / rate:.0f}x)",
                )
            )
    table = cm.markdown_table(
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
    pc_table = cm.markdown_table(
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
    check_lines = []
    for mode in MODES:
        for dtype in ("float32", "float64"):
            ch = results[dtype, mode]["checks"]
            check_lines.append(
                f"- XLA {mode}, {dtype}, NumPy vs jaxftc ({ch['batch']} runs x {ch['n_steps']} "
                f"steps, same noise): max state error {cm.fmt(max(ch['numpy_state_error']))}, "
                f"friction estimate {cm.fmt(ch['numpy_estimate_error'])}, metrics "
                f"{cm.fmt(max(ch['numpy_metric_error'].values()))} (relative to 1 + max |value|; "
                f"tolerance {ch['numpy_tolerance']:g}): {'PASS' if ch['numpy_ok'] else 'FAIL'}"
            )
        ch = results["float64", mode]["checks"]
        check_lines.append(
            f"- XLA {mode}, float64, python-control discrete vs jaxftc (same noise): max state "
            f"error {cm.fmt(max(ch['python_control_discrete_state_error']))}, friction estimate "
            f"{cm.fmt(ch['python_control_discrete_estimate_error'])}: "
            f"{'PASS' if ch['python_control_discrete_ok'] else 'FAIL'}"
        )
        check_lines.append(
            f"- XLA {mode}, float64, python-control continuous (solve_ivp RK45, rtol 1e-6, atol "
            f"1e-9) vs jaxftc (RK4, 1 ms), {ch['python_control_continuous_n_steps']} steps, no "
            f"noise, friction smoothing 1e-2: max state error "
            f"{cm.fmt(max(ch['python_control_continuous_state_error']))}, friction estimate "
            f"{cm.fmt(ch['python_control_continuous_estimate_error'])} (tolerance "
            f"{TOL_CONTINUOUS:g}): {'PASS' if ch['python_control_continuous_ok'] else 'FAIL'}"
        )
    prof_lines = []
    for mode in MODES:
        for dtype in ("float32", "float64"):
            p = results[dtype, mode]["profile"]
            el = p["elementwise_ns_per_element"]
            noise = p["noise_ns_per_run_step"]
            prof_lines.append(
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
    for dtype in ("float32", "float64"):
        per_step = {
            mode: {r["batch"]: 1e9 / r["rate_jax_1"] for r in results[dtype, mode]["rows"]}
            for mode in MODES
        }
        prof_lines.append(cm.per_mode_line(f"{dtype}, ns per run-step (1 device)", per_step))
    md = "\n".join(
        [
            "# Closed-loop throughput (run-steps/s)",
            "",
            f"Machine: {cm.machine_line(prov)}. Devices: {ndev} XLA CPU devices. jaxftc noise "
            f"stream: `{args.noise_stream}`.",
            "Ratios are medians of interleaved rounds (robust to load from other work; the load "
            "average is in the machine line).",
            "",
            table,
            "",
            cm.MODES_NOTE
            + " NumPy and python-control are timed in the same process as the jaxftc row they are "
            "compared with.",
            "",
            pc_table,
            "",
            "## Cross-checks",
            "",
            *check_lines,
            "",
            "## Goals",
            "",
            *[f"- {g['line']}" for g in goals],
            "",
            "## Profile",
            "",
            *prof_lines,
        ]
    )
    plt = cm.figure()
    fig, axs = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
    for ax, dtype in zip(axs, ("float32", "float64"), strict=True):
        cm.plot_modes(ax, results, dtype, "jaxftc", ndev)
        rs = results[dtype, "default"]["rows"]
        ax.plot(
            [r["batch"] for r in rs], [r["rate_numpy"] for r in rs], "^-", c="C1", label="NumPy RK4"
        )
        if dtype == "float64":
            pc = results["float64", "default"]["python_control"]
            ax.plot([1], [pc["rate"]["discrete"]], "kx", ms=9, label="python-control discrete")
            ax.plot([1], [pc["rate"]["continuous"]], "k+", ms=11, label="python-control continuous")
        ax.set(xscale="log", yscale="log", xlabel="batch (runs)", title=f"closed loop, {dtype}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axs[0].set_ylabel("run-steps/s")
    payload = dict(
        benchmark="closed_loop_throughput",
        quick=args.quick,
        repeats=repeats,
        provenance=prov,
        rows=rows,
        python_control={m: results["float64", m]["python_control"] for m in MODES},
        checks={f"{d}/{m}": v["checks"] for (d, m), v in results.items()},
        profile={f"{d}/{m}": v["profile"] for (d, m), v in results.items()},
        goals=goals,
        wall_s=time.perf_counter() - t0,
    )
    for p in cm.write_outputs(args.out, "closed_loop_throughput", md, payload, args.json, fig):
        cm.log(f"wrote {p}")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
