"""Peak memory of one gradient of the tuning objective, with and without rematerialisation.

Each case runs in a fresh subprocess (so peaks do not mix): it builds the default scenario with
the horizon asked (compensation on from 0 s, as ``jaxftc tune`` runs it by default), draws
``batch`` runs from the default distribution, compiles
``tuning.value_and_grad`` (beta, lambda; friction-estimate MSE; smooth friction 1e-3 m/s), and
reports

- ``xla_temp_MiB``: XLA's own accounting of the compiled program's temporary buffers
  (``compiled.memory_analysis()``), available without running it;
- ``rss_before_MiB``: the process's resident memory after compiling, before running;
- ``peak_rss_MiB``: the process's peak resident memory (``getrusage`` maxrss) after running
  the gradient once: everything, Python, JAX and the compiler included;
- ``run_s``: wall time of that gradient.

A case without remat whose XLA estimate exceeds ``--max-run-gib`` is compiled and analysed
but not run. Usage::

    python benchmarks/tuning_memory.py                      # the default cases
    python benchmarks/tuning_memory.py --case 64,20,1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

DEFAULT_CASES = ["64,20,1", "64,40,1", "64,20,0", "64,2,0", "64,5,0"]


def child(batch: int, duration: float, remat: bool, max_run_gib: float) -> dict:
    import resource
    import time

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import jaxftc
    import tuning
    from jaxftc.distribution import Distribution

    s = jaxftc.Scenario().with_overrides(
        {
            "simulation.duration": duration,
            "compensator.switch_on": 0.0,
            "friction.smoothing": 1e-3,
        }
    )
    dist = Distribution()
    ps = tuning.resolve(s, ["filter.beta", "filter.lam"], distribution=dist)
    objective = tuning.Objective(ps, (1.0, 0.0, 0.0), dist, remat=remat)
    loop = jaxftc.build(s)
    keys = tuning.run_keys(0, batch)
    z = jnp.log(jnp.asarray(ps.initial))
    compiled = tuning.value_and_grad.lower(z, objective, loop, keys).compile()
    ma = compiled.memory_analysis()
    temp = getattr(ma, "temp_size_in_bytes", float("nan"))

    def rss_mib():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20

    out = {
        "batch": batch,
        "duration_s": duration,
        "steps_per_run": s.n_steps,
        "remat": remat,
        "xla_temp_MiB": temp / 2**20,
        "rss_before_MiB": rss_mib(),
    }
    if not remat and temp / 2**30 > max_run_gib:
        out["ran"] = False
        return out
    t0 = time.perf_counter()
    j, g = jax.block_until_ready(compiled(z, loop, keys))
    out["run_s"] = time.perf_counter() - t0
    out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["ran"] = True
    out["objective"] = float(j)
    out["gradient"] = [float(x) for x in g]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--case",
        action="append",
        metavar="BATCH,SECONDS,REMAT",
        help="one case (repeatable), e.g. 64,20,1; default: " + " ".join(DEFAULT_CASES),
    )
    p.add_argument("--max-run-gib", type=float, default=4.0)
    p.add_argument("--json", metavar="FILE", help="also write the results here")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        b, d, r = args.child.split(",")
        print(json.dumps(child(int(b), float(d), r == "1", args.max_run_gib)))
        return 0
    results = []
    for case in args.case or DEFAULT_CASES:
        proc = subprocess.run(
            [sys.executable, __file__, "--child", case, "--max-run-gib", str(args.max_run_gib)],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(r)
        peak = f"{r['peak_rss_MiB']:.0f} MiB" if r["ran"] else "not run"
        print(
            f"batch {r['batch']:3d} x {r['duration_s']:5.1f} s  remat {int(r['remat'])}  "
            f"XLA temp {r['xla_temp_MiB']:8.1f} MiB  RSS before {r['rss_before_MiB']:6.0f} MiB  "
            f"peak RSS {peak}  " + (f"grad {r['run_s']:.1f} s" if r["ran"] else ""),
            flush=True,
        )
    if args.json:
        from jaxftc.provenance import machine, versions, write_json

        write_json(args.json, {"cases": results, "versions": versions(), "machine": machine()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
