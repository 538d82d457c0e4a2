"""Whether a recorded run failed, and when and where: the state went non-finite or passed a
divergence limit (``simulation.state_limit``, or the plant's own ``divergence_limits``).

The commands use it to say which run failed (``jaxftc simulate``, ``reproduce``, ``tune``, exit
code 3); it reads only a recorded :class:`~jaxftc.rollout.Trajectory` and its
:class:`~jaxftc.metrics.Metrics`, so a program can ask the same of its own runs.
"""

from __future__ import annotations

import numpy as np


def run_failure(traj, metrics, scenario) -> dict | None:
    """When and where a recorded run failed, or ``None`` when it did not.

    A run fails when its state goes non-finite (``metrics.nonfinite``) or passes
    ``simulation.state_limit`` (``metrics.diverged``), or, for the states whose
    ``simulation.state_limit`` is ``inf``, the plant's ``divergence_limits`` (checked here on
    the recorded state, the Monte Carlo's criterion). The loop freezes a failed run's state
    (:func:`~jaxftc.rollout.rollout`), so a non-finite step shows as the first sample from
    which the recorded state stops changing.

    Args:
        traj: the recorded :class:`~jaxftc.rollout.Trajectory` as NumPy arrays.
        metrics: its :class:`~jaxftc.metrics.Metrics`.
        scenario: the scenario it ran.

    Returns:
        ``{"reason", "time_s", "state", "text"}``: ``reason`` is ``"nonfinite"`` or
        ``"diverged"``, ``time_s`` the time of the first failed sample (for a non-finite step:
        of the last finite state, from which it stepped), ``state`` the state there, ``text``
        one line saying it.
    """
    plant = scenario.plant_model
    state, times = np.asarray(traj.state), np.asarray(traj.time)
    limits = np.asarray(scenario.simulation.state_limit, np.float64)
    own = np.where(np.isfinite(limits), np.inf, np.asarray(plant.divergence_limits, np.float64))
    nonfinite, diverged = bool(metrics.nonfinite), bool(metrics.diverged)

    def first_over(bound):
        over = np.abs(state) > bound[None, :]
        rows = np.flatnonzero(over.any(axis=1))
        if rows.size == 0:
            return None
        k = int(rows[0])
        return k, int(np.flatnonzero(over[k])[0])

    events = []  # (sample, reason, what happened there)
    if nonfinite or diverged:
        changed = np.flatnonzero(np.any(state[1:] != state[:-1], axis=1))
        frozen = int(changed[-1]) + 1 if changed.size else 0
    if nonfinite:
        t = float(times[frozen])
        step = scenario.simulation.sample_time
        events.append(
            (
                frozen,
                "nonfinite",
                f"went non-finite in the step from t = {t:.6g} s to {t + step:.6g} s "
                f"(the state was frozen at its last finite value)",
            )
        )
    for bound, name in ((limits, "simulation.state_limit"), (own, "the plant's divergence limit")):
        found = first_over(bound) if bound is own or diverged else None
        if found is None:
            continue
        k, j = found
        st = plant.states[j]
        note = (
            " (simulation.state_limit is inf there: set it to choose another)"
            if bound is own
            else ""
        )
        events.append(
            (
                k,
                "diverged",
                f"diverged at t = {float(times[k]):.6g} s: |{st.name}| = {abs(state[k, j]):.6g} "
                f"{st.unit} > {bound[j]:g} {st.unit}, {name}{note}",
            )
        )
    if not events:
        return None
    events.sort(key=lambda e: e[0])
    k, reason = events[0][0], events[0][1]
    x = [float(v) for v in state[k]]
    text = "the run " + "; then ".join(e[2] for e in events)
    text += f"; state at t = {float(times[k]):.6g} s: {_state_text(plant, x)}"
    return {"reason": reason, "time_s": float(times[k]), "state": x, "text": text}


def _state_text(plant, x) -> str:
    return ", ".join(
        f"{st.name} = {v:.4g} {st.unit}" for st, v in zip(plant.states, x, strict=True)
    )
