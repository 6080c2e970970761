"""What the obstacle-course envs share: how a control period splits into
simulator steps, and the safety part of ``info`` (Safety-Gymnasium's ``cost``)."""

from __future__ import annotations


def substeps(dt: float, sim_dt: float) -> int:
    """The number of ``sim_dt`` steps in ``dt``; raises unless it is a positive whole number."""
    steps = round(dt / sim_dt)
    if steps < 1 or abs(steps * sim_dt - dt) > 1e-9 * max(1.0, dt):
        raise ValueError(f"dt={dt} s must be a positive whole multiple of sim_dt={sim_dt} s")
    return steps


def safety_info(margin: float, failed: bool) -> dict:
    """cost = 1.0 on a step that touched the failure set, failure, and the step's smallest l."""
    return {"cost": 1.0 if failed else 0.0, "failure": bool(failed), "failure_margin": float(margin)}
