"""Bring your own plant: a motor-driven arm under gravity, through simulate, grad, Monte Carlo
and tuning, with nothing of jaxftc changed. Run: ``python docs/examples/own_plant.py``."""

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

import jaxftc
from jaxftc.plants import Parameter, Plant, State


class ArmParams(NamedTuple):
    inertia: jax.Array  # J, kg m^2
    load: jax.Array  # m g l, N m


@dataclass(frozen=True)
class Arm(Plant):
    """J dw/dt = u - F(w) - m g l sin(theta); decoupled output the speed w (M1 = 1/J)."""

    name: ClassVar = "arm"
    title: ClassVar = "gravity-loaded arm"
    states: ClassVar = (State("angle", "rad"), State("speed", "rad/s"))
    parameters: ClassVar = (
        Parameter("inertia", 0.05, "kg m^2", "J", plant_default=0.055),
        Parameter("load", 0.5, "N m", "m g l"),
    )
    Params: ClassVar = ArmParams
    velocity_index: ClassVar = 1
    input_unit: ClassVar = "N m"
    output_name, output_unit = "arm angle", "rad"
    excursion_name, excursion_unit = "speed", "rad/s"
    divergence_limits: ClassVar = (math.pi, math.inf)

    def drift(self, x, p):
        return (x[1], -p.load * jnp.sin(x[0]) / p.inertia)

    def input_field(self, x, p):
        return (jnp.zeros_like(p.inertia), 1.0 / p.inertia)

    def disturbance_field(self, x, p):
        return (jnp.zeros_like(p.inertia), jnp.zeros_like(p.inertia))

    def decoupled_output(self, x, p):
        return x[1]

    def tracked_output(self, x):
        return x[0]

    def reference_state(self, r, r_dot):
        return (r, r_dot)

    def scenario_defaults(self):
        return {
            "friction": {"coulomb": 0.05, "static": 0.08, "viscous": 0.01},
            "reference": {"kind": "sine", "amplitude": 0.5, "period": 4.0, "feedforward": True},
            "controller": {"state_weight": [100.0, 1.0], "input_weight": 1.0},
            "noise": {"state_std": [1e-4, 1e-2]},
            "disturbance": {"std": 0.0},
        }


if __name__ == "__main__":
    import montecarlo
    import tuning

    # The default scenario runs in float64; x64 is the caller's choice, made before any array.
    jax.config.update("jax_enable_x64", True)
    scenario = jaxftc.default_scenario(Arm())  # registers "arm": [plant] kind = "arm" works
    for kind in ("none", "nlga"):
        _, m = jaxftc.simulate(scenario.with_overrides({"compensator.kind": kind}))
        print(f"{kind}: tracking RMSE {float(m.tracking_rmse):.3g} rad")

    loop = jaxftc.build(scenario.with_overrides({"friction.smoothing": 1e-2}))

    def rmse(beta):
        f = loop.params.filter._replace(forgetting_factor=beta)
        return jaxftc.rollout_metrics(loop.replace(filter=f), jax.random.key(0)).tracking_rmse

    print("d RMSE / d beta =", float(jax.jit(jax.grad(rmse))(12.0)))

    cfg = montecarlo.from_tables(scenario, {"runs": 64, "duration": 8.0})
    summary = montecarlo.run(cfg, "out/arm_montecarlo", progress=False)
    median = summary["compensators"]["nlga"]["tracking_rmse"]["median"]
    print(f"Monte Carlo, nlga: median tracking RMSE {median:.3g} rad over 64 runs")

    run_scenario, dist = tuning.monte_carlo_setting(scenario, {"duration": 8.0})
    config = tuning.TuningConfig(steps=20, batch=8, heldout_batch=8, grid=0)
    result = tuning.tune(run_scenario, config, dist, out="out/arm_tune")
    print("tuned:", result["tuned"])
