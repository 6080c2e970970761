"""Pictures of a certificate: a BRT slice, the failure set, filtered trajectories (PNG)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

# The backend is the user's (a notebook's inline one, a window, Agg where there is no display):
# a library does not choose it.
import matplotlib.pyplot as plt
import numpy as np
import torch

from safe_gym.certificate import Certificate

__all__ = ["brt_slice", "rollout"]


def rollout(env, agent_policy, state, max_steps: int = 200):
    """States [T+1, n] and intervention flags [T] of one episode from ``state``."""
    obs, _ = env.reset(options={"state": state})
    states, flags = [np.asarray(env.unwrapped.state)], []
    for _ in range(max_steps):
        obs, _, terminated, truncated, info = env.step(agent_policy(obs))
        states.append(np.asarray(env.unwrapped.state))
        flags.append(bool(info.get("safety", {}).get("intervened", False)))
        if terminated or truncated:
            break
    return np.array(states), np.array(flags)


def brt_slice(certificate: Certificate, state: Sequence[float], dims: tuple[int, int] = (0, 1),
              resolution: int = 201, trajectories: Sequence[tuple[np.ndarray, np.ndarray, str]] = (),
              path: str | Path | None = None, title: str | None = None):
    """V on the plane of ``dims`` through ``state``: the BRT {V <= 0} shaded, its edge in
    black, the threshold level dashed, the failure set in red, and trajectories
    (states [T+1, n], intervention flags [T], label) with intervened steps marked.
    Saves a PNG to ``path`` when given; returns the figure."""
    data = certificate.problem_data
    lo, hi = np.asarray(data["state_low"]), np.asarray(data["state_high"])
    names = data.get("state_names") or [f"x{i}" for i in range(len(lo))]
    a, b = dims
    if a == b or not (0 <= a < len(lo) and 0 <= b < len(lo)) or len(state) != len(lo):
        raise ValueError(f"brt_slice needs two different axes of the {len(lo)}-D state and a state of "
                         f"{len(lo)} numbers, got dims={dims} and a state of {len(state)}")
    ga, gb = np.linspace(lo[a], hi[a], resolution), np.linspace(lo[b], hi[b], resolution)
    pts = np.tile(np.asarray(state, dtype=np.float64), (resolution * resolution, 1))
    mesh_a, mesh_b = np.meshgrid(ga, gb, indexing="xy")
    pts[:, a], pts[:, b] = mesh_a.ravel(), mesh_b.ravel()
    values = certificate.value(torch.as_tensor(pts)).double().numpy().reshape(resolution, resolution)
    fig, ax = plt.subplots(figsize=(6, 5.2))
    mesh = ax.pcolormesh(ga, gb, values, cmap="RdBu", vmin=-abs(values).max(), vmax=abs(values).max(),
                         shading="auto")
    fig.colorbar(mesh, ax=ax, label="V(x)")
    ax.contour(ga, gb, values, levels=[0.0], colors="k", linewidths=1.5)
    if certificate.threshold > 0:
        ax.contour(ga, gb, values, levels=[certificate.threshold], colors="k", linestyles="--", linewidths=1)
    if certificate.problem is not None:
        margin = certificate.problem.failure_margin(torch.as_tensor(pts)).double().numpy()
        ax.contour(ga, gb, margin.reshape(resolution, resolution), levels=[0.0], colors="r", linewidths=2)
    for states, flags, label in trajectories:
        ax.plot(states[:, a], states[:, b], lw=1.5, label=label)
        hit = np.nonzero(flags)[0]
        if len(hit):
            ax.scatter(states[hit, a], states[hit, b], s=12, marker="x", color="orange", zorder=3)
    fixed = ", ".join(f"{names[i]}={state[i]:.2f}" for i in range(len(state)) if i not in dims)
    ax.set(xlabel=names[a], ylabel=names[b], title=title or f"BRT slice ({fixed})", aspect="equal")
    if trajectories:
        ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return fig
