"""Figures (PNG, matplotlib's Agg backend): one trajectory, and the paper's Figs. 3-6, labelled
from the plant (its tracked output, excursion, sliding velocity and units)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxftc.estimators import COLORS  # noqa: E402  (one colour per estimator, the registry's)

LABELS = {
    "none": "feedback only",
    "nlga": "feedback + NLGA-AF",
    "model": "feedback + Coulomb/viscous model",
    "oracle": "feedback + true friction",
}


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path


def _shade_compensated(ax, switch_on, t_end):
    if switch_on < t_end:
        ax.axvspan(switch_on, t_end, color="0.93", zorder=0, lw=0)


def trajectory(traj, scenario, path) -> Path:
    """:func:`trajectory_figure` saved as a PNG."""
    return _save(trajectory_figure(traj, scenario), path)


def trajectory_figure(traj, scenario):
    """One run: the tracked output against its reference, the tracking error on its own scale
    (the metric ``simulate`` reports), the excursion, the control, and the true friction with
    the estimate the compensator applies (and the NLGA and model-based estimates, which every
    run computes)."""
    from jaxftc import estimators

    plant = scenario.plant_model
    kind = scenario.compensator.kind
    t = np.asarray(traj.time)
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    on = scenario.compensator.switch_on
    for ax in axes:
        _shade_compensated(ax, on, t[-1])
    axes[0].plot(t, traj.reference, "k--", lw=1, label="reference")
    axes[0].plot(t, traj.output, color="tab:blue", lw=1.2, label=plant.output_name)
    axes[0].set_ylabel(f"{plant.output_name} [{plant.output_unit}]")
    axes[0].legend(loc="upper right", fontsize=8)
    error = np.asarray(traj.output) - np.asarray(traj.reference)
    axes[1].plot(t, error, color="tab:blue", lw=0.8)
    axes[1].axhline(0.0, color="k", lw=0.5)
    axes[1].set_ylabel(f"tracking error [{plant.output_unit}]")
    axes[2].plot(t, traj.excursion, color="tab:purple", lw=1)
    axes[2].set_ylabel(f"{plant.excursion_name} [{plant.excursion_unit}]")
    axes[3].plot(t, traj.control, color="0.3", lw=0.6)
    axes[3].set_ylabel(f"u [{plant.input_unit}]")
    axes[4].plot(t, traj.friction, color="k", lw=0.9, label="true friction")
    if kind not in ("nlga", "model", "none", "oracle"):
        axes[4].plot(
            t, traj.estimate, color=estimators.color(kind), lw=0.9, label=f"{kind} estimate"
        )
    # Every run computes these two; faint where another estimate is the applied one.
    for name, values, label in (
        ("nlga", traj.friction_estimate, "NLGA estimate"),
        ("model", traj.model_friction_estimate, "model-based estimate"),
    ):
        alpha = 1.0 if kind in (name, "none", "oracle") else 0.45
        axes[4].plot(t, values, color=COLORS[name], lw=0.8, alpha=alpha, label=label)
    axes[4].set_ylabel(f"friction [{plant.input_unit}]")
    axes[4].set_xlabel("time [s]")
    axes[4].legend(loc="upper right", fontsize=8)
    applied = "" if kind in ("none", "oracle") else f"; applied: {kind} estimate"
    axes[0].set_title(
        f"{plant.title}, compensator: {kind} (on from t = {on:g} s, shaded{applied})",
        fontsize=10,
    )
    return fig


def friction_models(friction_params, path, v_max=0.15, plant=None, offset=0.0) -> Path:
    """Paper Fig. 3: Stribeck (Eq. 16) and Coulomb+viscous (Eq. 17) against velocity."""
    from jaxftc import friction

    v = np.linspace(-v_max, v_max, 4001)
    state = plant.states[plant.velocity_index] if plant is not None else None
    force_unit = plant.input_unit if plant is not None else "N"
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(
        v,
        np.asarray(friction.stribeck(v, friction_params)) + offset,
        color="tab:blue",
        label="Stribeck + viscous (Eq. 16, plant)",
    )
    ax.plot(
        v,
        np.asarray(friction.coulomb_viscous(v, friction_params)) + offset,
        color="tab:red",
        ls="--",
        label="Coulomb + viscous (Eq. 17, model-based compensator)",
    )
    ax.axhline(0, color="0.7", lw=0.6)
    ax.axvline(0, color="0.7", lw=0.6)
    ax.set_xlabel(
        f"{state.name.replace('_', ' ')} [{state.unit}]" if state else "sliding velocity [m/s]"
    )
    ax.set_ylabel(f"friction [{force_unit}]")
    ax.set_title("Fig. 3: friction models")
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def friction_estimates(traj, path, t_range=None, switch_on=None, unit="N") -> Path:
    """Paper Fig. 4: true friction, NLGA estimate and model-based estimate on one run; a
    dotted line marks the switch-on of the compensation."""
    t = np.asarray(traj.time)
    sel = slice(None) if t_range is None else (t >= t_range[0]) & (t <= t_range[1])
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t[sel], np.asarray(traj.friction)[sel], color="k", lw=0.8, label="true friction")
    ax.plot(
        t[sel],
        np.asarray(traj.friction_estimate)[sel],
        color=COLORS["nlga"],
        lw=1,
        label="NLGA-AF estimate",
    )
    ax.plot(
        t[sel],
        np.asarray(traj.model_friction_estimate)[sel],
        color=COLORS["model"],
        lw=1,
        label="Coulomb/viscous model on filtered velocity",
    )
    if switch_on is not None and t[0] <= switch_on <= t[-1]:
        ax.axvline(switch_on, color="0.4", ls=":", lw=1, label="compensation on")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"friction [{unit}]")
    ax.set_title("Fig. 4: friction estimation")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=4)
    return _save(fig, path)


def tracking(
    trajs: Mapping[str, object], switch_on, path, t_range=None, title=None, plant=None
) -> Path:
    """Paper Figs. 5-6: the tracked output against the reference for several compensators."""
    fig, ax = plt.subplots(figsize=(9, 4.2))
    first = next(iter(trajs.values()))
    t = np.asarray(first.time)
    sel = slice(None) if t_range is None else (t >= t_range[0]) & (t <= t_range[1])
    if t_range is None:
        _shade_compensated(ax, switch_on, t[-1])
    ax.plot(t[sel], np.asarray(first.reference)[sel], "k--", lw=1, label="reference")
    for kind, tr in trajs.items():
        ax.plot(
            t[sel],
            np.asarray(tr.output)[sel],
            color=COLORS.get(kind),
            lw=1.1,
            label=LABELS.get(kind, kind),
        )
    ax.set_xlabel("time [s]")
    name, unit = (plant.output_name, plant.output_unit) if plant else ("output", "")
    ax.set_ylabel(f"{name} [{unit}]")
    ax.set_title(title or "Fig. 5: tracking")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=4)
    return _save(fig, path)
