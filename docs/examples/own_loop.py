"""Your own loop around jaxftc's step: ``init`` and ``step`` are the pieces ``rollout`` scans.

Here the loop is a plain ``lax.scan`` of ``step`` (add your own logging, early stopping or
supervision in ``body``); it reproduces ``jaxftc.rollout``'s trajectory exactly (float64): the
same closed loop, step by step.

Run: ``python docs/examples/own_loop.py``.
"""

import jax

jax.config.update("jax_enable_x64", True)  # float64: the caller's choice, before any array

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxftc  # noqa: E402

scenario = jaxftc.default_scenario("linear_axis").with_overrides(
    {"simulation.duration": 2.0, "compensator.switch_on": 0.5}
)
loop = jaxftc.build(scenario)
key = jax.random.key(0)


@jax.jit
def my_loop(loop, key):
    def body(state, k):
        state, out = jaxftc.step(loop, key, state, k)
        return state, out.trajectory

    steps = jnp.arange(loop.config.n_steps, dtype=jnp.uint32)
    _, trajectory = jax.lax.scan(body, jaxftc.init(loop, key), steps)
    return trajectory


mine = my_loop(loop, key)
reference, _ = jax.jit(jaxftc.rollout)(loop, key)
pairs = zip(mine, reference, strict=True)
worst = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in pairs)
print(f"own loop vs rollout: max abs difference {worst:.3g} over {loop.config.n_steps} samples")
assert worst == 0.0
