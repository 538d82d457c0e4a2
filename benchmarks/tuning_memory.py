"""Tuning memory: peak memory of one gradient of the tuning objective, with and without
rematerialisation.

    python -m benchmarks.tuning_memory [--quick] [--case BATCH,SECONDS,REMAT ...]
        [--max-run-gib G] [--json FILE] [--out DIR]

Each case runs in a fresh worker process (so that peaks do not mix): it builds the default
scenario with the horizon asked (compensation on from 0 s, as ``jaxftc tune`` runs it by
default), draws ``BATCH`` runs from the default distribution, compiles ``tuning.value_and_grad``
(beta, lambda; friction-estimate MSE; smooth friction 1e-3 m/s; float64), and reports

- ``xla_temp_MiB``: XLA's own accounting of the compiled program's temporary buffers
  (``compiled.memory_analysis()``), available without running it;
- ``rss_before_MiB``: the process's resident memory after compiling, before running;
- ``peak_rss_MiB``: the process's peak resident memory (``getrusage`` maxrss) after running
  the gradient once: everything, Python, JAX and the compiler included;
- ``run_s``: wall time of that gradient.

A case without remat whose XLA estimate exceeds ``--max-run-gib`` is compiled and analysed but
not run. Writes ``tuning_memory.{md,json}`` under ``--out``.
"""

from __future__ import annotations

import json
import sys

from benchmarks import harness as h

DEFAULT_CASES = ["64,20,1", "64,40,1", "64,20,0", "64,2,0", "64,5,0"]
QUICK_CASES = ["8,1,1", "8,1,0"]


def case(batch: int, duration: float, remat: bool, max_run_gib: float) -> dict:
    """Compile, analyse and (unless too large) run one gradient in this process."""
    import resource
    import time

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import jaxftc
    import tuning
    from jaxftc.distribution import Distribution

    s = jaxftc.Scenario().with_overrides(
        {"simulation.duration": duration, "compensator.switch_on": 0.0, "friction.smoothing": 1e-3}
    )
    dist = Distribution()
    ps = tuning.resolve(s, ["filter.beta", "filter.lam"], distribution=dist)
    weights = tuple(float(t == "friction_estimate") for t in tuning.TERMS)
    objective = tuning.Objective(ps, weights, dist, remat=remat)
    loop = jaxftc.build(s)
    keys = tuning.run_keys(0, batch)
    z = jnp.log(jnp.asarray(ps.initial))
    compiled = tuning.value_and_grad.lower(z, objective, loop, keys).compile()
    temp = getattr(compiled.memory_analysis(), "temp_size_in_bytes", float("nan"))
    with open("/proc/self/statm") as f:
        rss_before = int(f.read().split()[1]) * resource.getpagesize() / 2**20
    out = {
        "batch": batch,
        "duration_s": duration,
        "steps_per_run": s.n_steps,
        "remat": remat,
        "xla_temp_MiB": temp / 2**20,
        "rss_before_MiB": rss_before,
        "ran": remat or temp / 2**30 <= max_run_gib,
    }
    if out["ran"]:
        t0 = time.perf_counter()
        j, g = jax.block_until_ready(compiled(z, loop, keys))
        out["run_s"] = time.perf_counter() - t0
        out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out["objective"] = float(j)
        out["gradient"] = [float(x) for x in g]
    return out


def _parse_case(p, text: str) -> list:
    parts = text.split(",")
    try:
        batch, duration, remat = int(parts[0]), float(parts[1]), parts[2]
        if len(parts) == 3 and batch > 0 and duration > 0 and remat in ("0", "1"):
            return [batch, duration, remat == "1"]
    except (ValueError, IndexError):
        pass
    p.error(f"--case = {text!r}: must be BATCH,SECONDS,REMAT (BATCH > 0, SECONDS > 0, REMAT 0/1)")


def main(argv=None) -> int:
    p = h.parser(__doc__.splitlines()[0], "cases " + " ".join(QUICK_CASES), repeats=False)
    p.add_argument(
        "--case",
        action="append",
        metavar="BATCH,SECONDS,REMAT",
        help="one case (repeatable), e.g. 64,20,1; default: " + " ".join(DEFAULT_CASES),
    )
    p.add_argument("--max-run-gib", type=float, default=4.0, help="largest case run without remat")
    args = h.parse(p, argv)
    if not args.max_run_gib > 0:
        p.error(f"--max-run-gib = {args.max_run_gib}: must be positive")
    if args.worker:
        out = case(*json.loads(args.worker))
        print(json.dumps(dict(case=out, provenance=h.provenance("float64"))))
        return 0
    texts = args.case or (QUICK_CASES if args.quick else DEFAULT_CASES)
    specs = [_parse_case(p, t) for t in texts]
    cases, prov = [], None
    for spec in specs:
        res = h.run_worker("tuning_memory", [*spec, args.max_run_gib])
        cases.append(res["case"])
        prov = prov or res["provenance"]
        r = res["case"]
        peak = f"{r['peak_rss_MiB']:.0f} MiB" if r["ran"] else "not run"
        h.log(
            f"batch {r['batch']:3d} x {r['duration_s']:5.1f} s  remat {int(r['remat'])}  "
            f"XLA temp {r['xla_temp_MiB']:8.1f} MiB  peak RSS {peak}"
        )
    payload = dict(
        benchmark="tuning_memory",
        quick=args.quick,
        max_run_gib=args.max_run_gib,
        provenance=prov,
        cases=cases,
    )
    h.write_outputs(args, "tuning_memory", *report(payload))
    return 0


def report(payload: dict):
    """``(markdown, payload)`` of a result."""
    table = h.markdown_table(
        [
            "batch",
            "horizon (s)",
            "steps/run",
            "remat",
            "XLA temp (MiB)",
            "RSS before run (MiB)",
            "peak RSS (MiB)",
            "gradient (s)",
        ],
        [
            [
                r["batch"],
                r["duration_s"],
                r["steps_per_run"],
                "yes" if r["remat"] else "no",
                r["xla_temp_MiB"],
                r["rss_before_MiB"],
                r["peak_rss_MiB"] if r["ran"] else "not run",
                r.get("run_s", float("nan")),
            ]
            for r in payload["cases"]
        ],
    )
    md = "\n".join(
        [
            "# Tuning memory (one gradient of the tuning objective)",
            "",
            f"Machine: {h.machine_line(payload['provenance'])}.",
            "",
            "`tuning.value_and_grad` with respect to the filter's beta and lambda, friction-"
            "estimate MSE, default distribution, smooth friction 1e-3 m/s, float64, each case in "
            "a fresh process. XLA temp: `compiled.memory_analysis()`; peak RSS: the process's "
            "`ru_maxrss` after the gradient, Python, JAX and the compiler included. Cases "
            f"without remat whose XLA temp exceeds {payload['max_run_gib']:g} GiB are not run.",
            "",
            table,
        ]
    )
    return md, payload


if __name__ == "__main__":
    sys.exit(main())
