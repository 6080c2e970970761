"""The body under its low-level policy: a twist command in, 0.1 s of walking out.

``Walker`` holds a command for a whole number of policy steps, the policy
choosing the joint torques from proprioception and the command. A travel-frame
policy (``envs.quadruped.locomotion``, ``frame="travel"``) sees the command as
``travel_features`` of the body's travel heading, which the walker turns at the
commanded yaw rate after each policy step, as the training env does. ``transitions``
runs many such queries from set full states in a pool of worker processes, each
with its own MjData (MuJoCo releases nothing between processes, so both cores
work).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from envs.quadruped.body import FULL_DIM, Body
from envs.quadruped.locomotion import travel_features, wrap
from envs.quadruped.policy import POLICY_FILE, LowLevelPolicy

__all__ = ["Walker", "transitions"]


class Walker:
    """A Body driven by a LowLevelPolicy (the packaged one by default)."""

    def __init__(self, policy: LowLevelPolicy | None = None, frame_skip: int = 5) -> None:
        self.body = Body(frame_skip)
        self.policy = policy or LowLevelPolicy.load()
        self.travel = self.policy.meta.get("frame", "torso") == "travel"

    @property
    def frame(self) -> str:
        """How the policy reads its command: "torso", "travel", or "quarters" (travel, the
        legs relabelled by quarter turns: ``envs.quadruped.quarter_turn``)."""
        if not self.travel:
            return "torso"
        return "quarters" if self.policy.meta.get("quarter_turns") else "travel"

    def policy_steps(self, seconds: float) -> int:
        steps = round(seconds / self.body.policy_dt)
        if steps < 1 or abs(steps * self.body.policy_dt - seconds) > 1e-9:
            raise ValueError(f"{seconds} s is not a whole number of {self.body.policy_dt} s policy steps")
        return steps

    def walk(self, command, steps: int) -> bool:
        """Hold ``command`` for ``steps`` policy steps; True if the body fell on the way."""
        command = np.asarray(command, dtype=np.float64)
        self.body.last_command = command.copy()
        fell = False
        body = self.body
        for _ in range(steps):
            if self.travel:
                obs = np.concatenate([body.proprioception(), travel_features(command, body.heading, body.yaw())])
            else:
                obs = np.concatenate([body.proprioception(), command])
            body.apply(self.policy.act(obs))
            if self.travel:
                body.heading = wrap(body.heading + command[1] * body.policy_dt)
            fell = fell or body.fallen()
        return fell

    def transition(self, full, command, steps: int) -> np.ndarray:
        self.body.set_full(full)
        self.walk(command, steps)
        return self.body.get_full()


_WORKER: Walker | None = None


def _init(policy_path: str) -> None:
    global _WORKER
    _WORKER = Walker(LowLevelPolicy.load(policy_path))


def _run(args) -> np.ndarray:
    full, commands, seconds = args
    steps = _WORKER.policy_steps(seconds)
    return np.stack([_WORKER.transition(f, c, steps) for f, c in zip(full, commands)])


def transitions(full, commands, seconds: float = 0.1, workers: int | None = None, policy_path=None,
                pool: ProcessPoolExecutor | None = None) -> np.ndarray:
    """Full states [B, 40] and commands [B, 2] -> full states ``seconds`` later [B, 40].

    Rows are split among ``workers`` processes (default: the cores); pass a
    ``pool`` from ``make_pool`` to reuse one across calls."""
    full, commands = np.asarray(full, np.float64), np.asarray(commands, np.float64)
    if full.ndim != 2 or full.shape[1] != FULL_DIM or commands.shape != (len(full), 2):
        raise ValueError(f"need full states [B, {FULL_DIM}] and commands [B, 2], got {full.shape}, {commands.shape}")
    own = pool is None
    pool = pool or make_pool(workers, policy_path)
    try:
        parts = np.array_split(np.arange(len(full)), max(1, min(len(full), 16)))  # a few jobs per worker
        jobs = [(full[i], commands[i], seconds) for i in parts if len(i)]
        return np.concatenate(list(pool.map(_run, jobs)))
    finally:
        if own:
            pool.shutdown()


def make_pool(workers: int | None = None, policy_path=None) -> ProcessPoolExecutor:
    """Worker processes, each with a Walker of the given (default: packaged) policy."""
    return ProcessPoolExecutor(workers or os.cpu_count() or 1, mp_context=get_context("spawn"),
                               initializer=_init, initargs=(str(policy_path or POLICY_FILE),))
