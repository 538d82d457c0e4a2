"""PNG figures of an identification: the output fit and the identified friction curve.

Drawn on :class:`matplotlib.figure.Figure` directly (no pyplot state, no backend switch).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def output_figure(result, record, path) -> Path:
    """Measured against simulated output (the identified loop, exact friction) and the
    residual, over the record."""
    plant = result.scenario.plant_model
    unit = plant.output_unit
    t = record.time
    fig = Figure(figsize=(8, 5.5))
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    top.plot(t, record.output, color="0.2", lw=1.2, label="measured")
    top.plot(t, result.simulated, color="tab:red", lw=0.9, ls="--", label="identified loop")
    if record.reference is not None:
        top.plot(t, record.reference, color="tab:blue", lw=0.7, alpha=0.6, label="reference")
    top.set_ylabel(f"{plant.output_name} [{unit}]")
    top.legend(loc="upper right", fontsize=8)
    top.set_title(
        f"{result.method}: output error {result.rmse:.3g} {unit} ({result.relative_error:.3g} %)"
    )
    bottom.plot(t, result.simulated - record.output, color="tab:red", lw=0.7)
    bottom.axhline(0.0, color="0.5", lw=0.6)
    bottom.set_ylabel(f"simulated - measured [{unit}]")
    bottom.set_xlabel("time [s]")
    return _save(fig, path)


def friction_curve(scenario, velocity: np.ndarray) -> np.ndarray:
    """The steady-state friction force of ``scenario`` (its own smoothing) at ``velocity``,
    offset included (LuGre's steady state is its Stribeck curve)."""
    import jax.numpy as jnp

    from jaxftc import friction

    fr = scenario.friction
    p = friction.FrictionParams(
        *(jnp.asarray(float(getattr(fr, f))) for f in friction.FrictionParams._fields)
    )
    model = "stribeck" if fr.model == "lugre" else fr.model
    v = jnp.asarray(velocity)
    force = friction.friction_force(model, v, jnp.zeros_like(v), p)
    return np.asarray(force, np.float64) + fr.offset


def friction_figure(result, record, path) -> Path:
    """The identified friction curve over the record's velocities, with the inverse-dynamic
    points (force minus the identified inertia term, against the filtered velocity) behind
    it when the record has an input."""
    plant = result.scenario.plant_model
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    idim = result.idim
    if idim is not None:
        inertia = result.as_dict().get(idim.names[0] if idim.names[0].startswith("plant.") else "")
        mass = inertia if inertia is not None else idim.values[0]
        points = idim.force - mass * idim.acceleration
        ax.scatter(idim.velocity, points, s=3, color="0.6", alpha=0.5, label="force - M q''")
        vmax = float(np.max(np.abs(idim.velocity)))
    else:
        vmax = float(np.max(np.abs(np.gradient(record.output, record.sample_time))))
    v = np.linspace(-vmax, vmax, 801)
    ax.plot(v, friction_curve(result.scenario, v), color="tab:red", lw=1.5, label="identified")
    ax.axhline(0.0, color="0.7", lw=0.5)
    ax.axvline(0.0, color="0.7", lw=0.5)
    vel = plant.states[plant.velocity_index]
    ax.set_xlabel(f"{vel.name} [{vel.unit}]")
    ax.set_ylabel(f"friction [{plant.input_unit}]")
    ax.set_title(f"friction.model = {result.scenario.friction.model!r} ({result.method})")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)
