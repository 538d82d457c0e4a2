"""Why the training friction is ``tanh(v / eps)`` with ``eps = 1e-3 m/s``: a gradient study.

For each ``eps`` it prints the automatic gradient of the objective (beta, lambda in log space)
and central finite differences at steps ``h`` of 1e-3 and 1e-5 in log space, with their largest
relative disagreement. Agreement at ``h = 1e-5`` says the gradient is right *locally*;
agreement at ``h = 1e-3`` (a 0.1 % change of the gains) says it also describes the objective
on the scale the optimiser moves on. Run::

    python -m tuning.smoothing [--batch 4] [--duration 6] [--eps 0,1e-4,3e-4,1e-3,3e-3]

Measured (batch 4, 6 s, compensation on from 0 s, default distribution, float64):

=========  =====================  =====================
eps (m/s)  rel. error, h = 1e-3   rel. error, h = 1e-5
=========  =====================  =====================
0          1.9                    8.5e2
1e-4       1.8e1                  1.0e-1
3e-4       5.6e-2                 2.3e-6
1e-3       6.4e-4                 2.5e-8
3e-3       2.0e-4                 2.0e-8
=========  =====================  =====================

With the exact sign the gradient is meaningless (the switching is invisible to it). At 1e-4 the
slope ``Fs / eps`` is too stiff for RK4 at 1 ms, the surrogate chatters like the exact sign and
the objective is rough. 1e-3 is the smallest ``eps`` that is smooth on the optimiser's scale,
and it stays well below the Stribeck velocity (0.02 m/s), so the surrogate is the real friction
outside a narrow band around ``v = 0``; larger ``eps`` only adds bias (J = 0.0465 at 1e-3,
0.0419 at 3e-3, 0.0667 with the exact sign on the same runs).
"""

from __future__ import annotations

import argparse
import sys


def study(eps_values, batch: int = 4, duration: float = 6.0, seed: int = 0) -> list[dict]:
    """Rows ``{eps, objective, gradient, fd: {h: gradient}, disagreement: {h: max rel}}``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxftc
    from jaxftc.distribution import Distribution

    from . import objective as obj
    from .parameters import resolve

    dist = Distribution()
    rows = []
    for eps in eps_values:
        s = jaxftc.Scenario().with_overrides(
            {
                "friction.smoothing": eps,
                "simulation.duration": duration,
                "compensator.switch_on": 0.0,
            }
        )
        ps = resolve(s, ["filter.beta", "filter.lam"], distribution=dist)
        o = obj.Objective(ps, (1.0, 0.0, 0.0), dist, remat=True)
        loop = jaxftc.build(s)
        keys = obj.run_keys(seed, batch)
        z = jnp.log(jnp.asarray(ps.initial))
        j, g = obj.value_and_grad(z, o, loop, keys)
        g = np.asarray(g)
        f = jax.jit(lambda z, o=o, loop=loop, keys=keys: obj.loss(z, o, loop, keys))
        row = {"eps": eps, "objective": float(j), "gradient": g.tolist(), "fd": {}, "rel": {}}
        for h in (1e-3, 1e-5):
            fd = np.array([(f(z + h * e) - f(z - h * e)) / (2 * h) for e in np.eye(len(z))])
            row["fd"][h] = fd.tolist()
            row["rel"][h] = float(np.max(np.abs(fd - g) / np.abs(g)))
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tuning.smoothing", description=__doc__)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--eps", default="0,1e-4,3e-4,1e-3,3e-3")
    args = p.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    rows = study([float(e) for e in args.eps.split(",")], args.batch, args.duration)
    print("eps (m/s)   J            dJ/dlog beta  dJ/dlog lam   rel. err h=1e-3  h=1e-5")
    for r in rows:
        print(
            f"{r['eps']:<10.3g}  {r['objective']:.6g}  {r['gradient'][0]:+.5e}  "
            f"{r['gradient'][1]:+.5e}  {r['rel'][1e-3]:.2e}         {r['rel'][1e-5]:.2e}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
