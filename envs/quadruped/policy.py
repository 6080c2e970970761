"""The shipped low-level policy: proprioception + command -> joint torques.

A PPO policy trained by ``research.quadruped.train_policy`` and exported as one
safetensors file (no pickle): the observation normaliser's mean and variance,
the actor's layers, and a JSON header (activation, clip, command box, how it was
trained, its measured tracking error). It runs in numpy: one observation costs
a few microseconds, which matters in the black box's worker processes.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from envs.quadruped._files import load_arrays, save_arrays

__all__ = ["POLICY_FILE", "TRAVEL_POLICY_FILE", "LowLevelPolicy", "tracking_error"]

POLICY_FILE = Path(__file__).with_name("data") / "policy.safetensors"
# The travel-frame policy with quarter turns (envs.quadruped.locomotion, quarter_turn).
TRAVEL_POLICY_FILE = POLICY_FILE.with_name("travel_policy.safetensors")


class LowLevelPolicy:
    """Deterministic actor: a = clip(W_k tanh(... tanh(W_1 norm(obs) + b_1) ...) + b_k, -1, 1).

    A policy trained through the mirror (``meta["mirror"]``, see ``envs.quadruped.mirror``)
    acts on a negative commanded yaw rate as the mirror image of itself on the positive one;
    a travel-frame policy trained with quarter turns (``meta["quarter_turns"]``, see
    ``envs.quadruped.quarter_turn``) acts on the body relabelled so that it walks within
    45 degrees of its torso axis.
    """

    def __init__(self, mean, var, weights, biases, *, clip_obs: float = 10.0, epsilon: float = 1e-8,
                 meta: dict | None = None) -> None:
        self.mean, self.scale = np.asarray(mean, np.float64), 1.0 / np.sqrt(np.asarray(var, np.float64) + epsilon)
        self.weights = [np.asarray(w, np.float64) for w in weights]
        self.biases = [np.asarray(b, np.float64) for b in biases]
        self.clip_obs, self.epsilon, self.meta = float(clip_obs), float(epsilon), dict(meta or {})
        self.var = np.asarray(var, np.float64)  # the normaliser's, as trained

    @property
    def obs_dim(self) -> int:
        return self.weights[0].shape[1]

    def act(self, obs) -> np.ndarray:
        """[obs_dim] or [B, obs_dim] -> actions in [-1, 1]; raises for another width or NaN."""
        obs = np.asarray(obs, np.float64)
        if obs.shape[-1:] != (self.obs_dim,) or obs.ndim > 2 or not np.isfinite(obs).all():
            raise ValueError(f"observations must be finite, [{self.obs_dim}] or [B, {self.obs_dim}]; got {obs.shape}")
        if self.meta.get("quarter_turns"):
            from envs.quadruped import quarter_turn  # as the mirror: it needs the body's layout

            return quarter_turn.act(self._net, obs)
        if not self.meta.get("mirror"):
            return self._net(obs)
        from envs.quadruped import mirror  # imported here: the mirror needs the MuJoCo body's layout

        flip = obs[..., -1] < 0
        out = self._net(np.where(flip[..., None], mirror.observation(obs), obs))
        return np.where(flip[..., None], mirror.action(out), out)

    def _net(self, obs: np.ndarray) -> np.ndarray:
        h = np.clip((obs - self.mean) * self.scale, -self.clip_obs, self.clip_obs)
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = np.tanh(h @ w.T + b)
        return np.clip(h @ self.weights[-1].T + self.biases[-1], -1.0, 1.0)

    def fingerprint(self) -> str:
        """A digest of what the policy does (normaliser, layers, and the flags that change how it
        acts), not of how it was trained: a certificate records it, so that one made under
        another policy is not taken for this one's."""
        h = hashlib.sha256()
        for a in (self.mean, self.var, *self.weights, *self.biases):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
        acting = {k: self.meta.get(k) for k in ("mirror", "quarter_turns", "frame")}
        h.update(json.dumps({"clip_obs": self.clip_obs, "epsilon": self.epsilon, **acting}, sort_keys=True).encode())
        return h.hexdigest()[:16]

    def save(self, path) -> None:
        tensors = {"obs_mean": self.mean, "obs_var": self.var}
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            tensors[f"layer{i}.weight"], tensors[f"layer{i}.bias"] = w, b
        header = {"clip_obs": self.clip_obs, "epsilon": self.epsilon, "layers": len(self.weights), **self.meta}
        save_arrays(path, {k: np.ascontiguousarray(v) for k, v in tensors.items()}, header)

    @classmethod
    def load(cls, path=None) -> LowLevelPolicy:
        """The packaged policy by default."""
        path = Path(path or POLICY_FILE)
        if not path.exists():
            raise FileNotFoundError(f"no low-level policy at {path}: train one with "
                                    "python -m research.quadruped.train_policy")
        t, header = load_arrays(path, "low-level policy", ("obs_mean", "obs_var", "layer0.weight"))
        n = header.pop("layers")
        return cls(t["obs_mean"], t["obs_var"], [t[f"layer{i}.weight"] for i in range(n)],
                   [t[f"layer{i}.bias"] for i in range(n)], clip_obs=header.pop("clip_obs"),
                   epsilon=header.pop("epsilon"), meta=header)


def tracking_error(policy: LowLevelPolicy, commands, seconds: float = 4.0, settle: float = 1.0,
                   seed: int = 0, frame: str | None = None, headings: int = 12) -> dict:
    """Hold each command for ``seconds`` from a standing start; after ``settle``
    seconds, the mean |v_x - v_x^c| and |r - r^c|, and the falls, per command and overall.

    A travel-frame policy (``meta["frame"] == "travel"``, see ``envs.quadruped.locomotion``)
    turns its heading exactly, so it is measured by its speed along the heading and
    across it instead (``v_error``, ``lateral_error``), each command from ``headings``
    headings evenly round the torso (12: every 30 degrees; a quarter-turn policy then meets
    its torso axis and 30 degrees either side of it)."""
    from envs.quadruped.locomotion import LocomotionEnv

    frame = frame or policy.meta.get("frame", "torso")
    env = LocomotionEnv(command_period=1e9, max_steps=10 ** 9, frame=frame)
    if frame == "travel" and not (isinstance(headings, int) and headings >= 1):
        raise ValueError(f"headings is a positive whole number, got {headings!r}")
    headings = tuple(2 * math.pi * i / headings for i in range(headings)) if frame == "travel" else (None,)
    rows = []
    for k, command in enumerate(np.asarray(commands, np.float64)):
        for heading in headings:
            rows.append(_hold(env, policy, command, heading, seconds, settle, seed + k))
    ok = [r for r in rows if not r["fell"]]
    second = "lateral_error" if frame == "travel" else "yaw_rate_error"
    speeds = sorted({r["command"][0] for r in ok})  # standing still on speed v costs v
    by_speed = {f"{v:g}": float(np.mean([r["v_error"] for r in ok if r["command"][0] == v])) for v in speeds}
    return {"per_command": rows, "falls": len(rows) - len(ok), "v_error_by_speed": by_speed,
            "v_error": float(np.mean([r["v_error"] for r in ok])) if ok else None,
            second: float(np.mean([r[second] for r in ok])) if ok else None}


def _hold(env, policy: LowLevelPolicy, command, heading, seconds: float, settle: float, seed: int) -> dict:
    env.reset(seed=seed)
    env.command = command.copy()
    env.body.last_command = command.copy()
    if heading is not None:
        env.travel = env.body.yaw() + heading
    obs = env._obs()
    steps, settle_steps = round(seconds / env.body.policy_dt), round(settle / env.body.policy_dt)
    dv, dr, fell = [], [], False
    for i in range(steps):
        obs, _, fallen, _, info = env.step(policy.act(obs))
        if fallen:
            fell = True
            break
        if i >= settle_steps:
            if heading is None:
                vx, _, r = info["twist"]
                dv.append(abs(vx - command[0]))
                dr.append(abs(r - command[1]))
            else:
                along, across = info["along_across"]
                dv.append(abs(along - command[0]))
                dr.append(abs(across))
    row = {"command": command.tolist(), "fell": fell, "v_error": float(np.mean(dv)) if dv else None}
    if heading is None:
        row["yaw_rate_error"] = float(np.mean(dr)) if dr else None
    else:
        row.update(heading=heading, lateral_error=float(np.mean(dr)) if dr else None)
    return row
