"""The few array operations the dynamics need, for torch tensors, numpy arrays
and Python floats alike, so each system's equations are written once."""

from __future__ import annotations

import math

import numpy as np
import torch


class _Torch:
    cos, sin, tan, sqrt, atan, atan2 = torch.cos, torch.sin, torch.tan, torch.sqrt, torch.atan, torch.atan2

    @staticmethod
    def where(c, a, b):
        return torch.where(c, a, b)

    @staticmethod
    def maximum(a, b):
        return torch.clamp(a, min=b) if not isinstance(b, torch.Tensor) else torch.maximum(a, b)

    @staticmethod
    def minimum(a, b):
        return torch.clamp(a, max=b) if not isinstance(b, torch.Tensor) else torch.minimum(a, b)

    @staticmethod
    def clip(a, lo, hi):
        return torch.clamp(a, lo, hi)


class _Numpy:
    cos, sin, tan, sqrt, atan, atan2 = np.cos, np.sin, np.tan, np.sqrt, np.arctan, np.arctan2
    where, maximum, minimum = staticmethod(np.where), staticmethod(np.maximum), staticmethod(np.minimum)

    @staticmethod
    def clip(a, lo, hi):
        return np.clip(a, lo, hi)


class _Scalar:
    cos, sin, tan, sqrt, atan, atan2 = math.cos, math.sin, math.tan, math.sqrt, math.atan, math.atan2
    maximum, minimum = staticmethod(max), staticmethod(min)

    @staticmethod
    def where(c, a, b):
        return a if c else b

    @staticmethod
    def clip(a, lo, hi):
        return min(max(a, lo), hi)


def ops_for(a):
    """The operation set matching ``a``'s type."""
    if isinstance(a, torch.Tensor):
        return _Torch
    if isinstance(a, np.ndarray | np.generic):
        return _Numpy
    return _Scalar


def stack_last(cols, like):
    """Stack a list of [...] columns into [..., d] of ``like``'s kind.

    For torch, stacking on a new leading axis and moving it last keeps every
    column contiguous, which is what lets compiled kernels vectorise. A single
    numpy state [d] comes back from Python floats as a float64 array.
    """
    if isinstance(like, torch.Tensor):
        return torch.stack(cols, 0).movedim(0, -1)
    if like.ndim == 1:
        return np.array(cols, dtype=np.float64)
    return np.stack(cols, axis=-1)


def columns(x):
    """Split [..., d] into a list of d columns [...].

    A single numpy state [d] splits into Python floats: on one state, scalar
    arithmetic is an order of magnitude faster than numpy's.
    """
    if isinstance(x, torch.Tensor):
        return list(x.unbind(-1))
    if x.ndim == 1:
        return x.tolist()
    return [x[..., i] for i in range(x.shape[-1])]
