"""Figures (PNG, matplotlib's Agg backend): one trajectory, and the paper's Figs. 3-6."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {"none": "0.45", "nlga": "tab:blue", "model": "tab:red", "oracle": "tab:green"}
LABELS = {
    "none": "LQR only",
    "nlga": "LQR + NLGA-AF",
    "model": "LQR + Coulomb/viscous model",
    "oracle": "LQR + true friction",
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
    """Position vs reference, pole angle, control, friction and its estimates of one run."""
    t = np.asarray(traj.time)
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    on = scenario.compensator.switch_on
    for ax in axes:
        _shade_compensated(ax, on, t[-1])
    axes[0].plot(t, traj.reference, "k--", lw=1, label="reference")
    axes[0].plot(t, traj.state[:, 0], color="tab:blue", lw=1.2, label="cart position")
    axes[0].set_ylabel("x_p [m]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].plot(t, traj.state[:, 2], color="tab:purple", lw=1)
    axes[1].set_ylabel("theta [rad]")
    axes[2].plot(t, traj.control, color="0.3", lw=0.6)
    axes[2].set_ylabel("u [N]")
    axes[3].plot(t, traj.friction, color="k", lw=0.8, label="true friction")
    axes[3].plot(t, traj.friction_estimate, color=COLORS["nlga"], lw=0.8, label="NLGA estimate")
    axes[3].plot(
        t, traj.model_friction_estimate, color=COLORS["model"], lw=0.8, label="model-based estimate"
    )
    axes[3].set_ylabel("friction [N]")
    axes[3].set_xlabel("time [s]")
    axes[3].legend(loc="upper right", fontsize=8)
    axes[0].set_title(
        f"compensator: {scenario.compensator.kind} (on from t = {on:g} s, shaded)", fontsize=10
    )
    return _save(fig, path)


def friction_models(friction_params, path, v_max=0.15) -> Path:
    """Paper Fig. 3: Stribeck (Eq. 16) and Coulomb+viscous (Eq. 17) against velocity."""
    from . import friction

    v = np.linspace(-v_max, v_max, 4001)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(
        v,
        np.asarray(friction.stribeck(v, friction_params)),
        color="tab:blue",
        label="Stribeck + viscous (Eq. 16, plant)",
    )
    ax.plot(
        v,
        np.asarray(friction.coulomb_viscous(v, friction_params)),
        color="tab:red",
        ls="--",
        label="Coulomb + viscous (Eq. 17, model-based compensator)",
    )
    ax.axhline(0, color="0.7", lw=0.6)
    ax.axvline(0, color="0.7", lw=0.6)
    ax.set_xlabel("cart velocity [m/s]")
    ax.set_ylabel("friction force [N]")
    ax.set_title("Fig. 3: friction models")
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def friction_estimates(traj, path, t_range=None) -> Path:
    """Paper Fig. 4: true friction, NLGA estimate and model-based estimate on one run."""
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
    ax.set_xlabel("time [s]")
    ax.set_ylabel("friction force [N]")
    ax.set_title("Fig. 4: friction estimation")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3)
    return _save(fig, path)


def tracking(trajs: Mapping[str, object], switch_on, path, t_range=None, title=None) -> Path:
    """Paper Figs. 5-6: cart position against the reference for several compensators."""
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
            np.asarray(tr.state[:, 0])[sel],
            color=COLORS.get(kind),
            lw=1.1,
            label=LABELS.get(kind, kind),
        )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("cart position [m]")
    ax.set_title(title or "Fig. 5: tracking of a sawtooth reference")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=4)
    return _save(fig, path)
