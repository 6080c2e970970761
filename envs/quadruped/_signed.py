"""Signed permutations of the Ant's joints and torques: the body's symmetries
(``mirror``, ``quarter_turn``) rename legs and flip some angles' signs."""

from __future__ import annotations

import numpy as np

from envs.quadruped.body import ACTION_DIM


def permute(x, source: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """x[..., source] * sign, for joint angles or rates (qpos/qvel order)."""
    x = np.asarray(x, np.float64)
    return x[..., source] * sign


def torques(a, source: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """The same for joint torques (actuator order, [..., 8]), with a width check."""
    a = np.asarray(a, np.float64)
    if a.shape[-1:] != (ACTION_DIM,):
        raise ValueError(f"joint torques are {ACTION_DIM} numbers, got {a.shape}")
    return a[..., source] * sign
