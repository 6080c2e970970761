"""Checks at the package's boundary: each names the argument, its value and what is allowed.

Public entry points (the filter and its rules, ``compute_certificate``, ``verify``,
``evaluate``, the CLI, ``Certificate.load``) call these once, before any work, so that a wrong
number is refused in one line instead of failing, or silently doing nothing, later.
"""

from __future__ import annotations

import json
import math
import numbers

import gymnasium as gym

__all__ = ["env_instance", "integer", "number"]


def number(name: str, value, *, low: float | None = None, high: float | None = None,
           low_open: bool = False, high_open: bool = False) -> float:
    """``value`` as a finite float inside [low, high] (an end open when ``*_open``), else raise.

    A bool, a string or None is a TypeError (``True`` is not a threshold); NaN, an infinity or a
    number outside the bounds a ValueError."""
    value = _scalar(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    try:
        x = float(value)
    except OverflowError:  # an int beyond any float
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if (low is not None and (x < low or (low_open and x == low))) or \
            (high is not None and (x > high or (high_open and x == high))):
        raise ValueError(f"{name} must be a number {_interval(low, high, low_open, high_open)}, got {value!r}")
    return x


def integer(name: str, value, *, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an int inside [low, high], else raise; 7.0 is accepted, 7.5 and True are not."""
    value = _scalar(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if not isinstance(value, numbers.Integral) and not (math.isfinite(value) and float(value).is_integer()):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    n = int(value)
    if (low is not None and n < low) or (high is not None and n > high):
        raise ValueError(f"{name} must be an integer {_interval(low, high, False, False)}, got {value!r}")
    return n


def env_instance(name: str, env) -> gym.Env:
    """``env`` if it is a Gymnasium env; a TypeError that says how to make one otherwise."""
    if isinstance(env, gym.Env):
        return env
    hint = f" (make it first: gym.make({env!r}))" if isinstance(env, str) else ""
    raise TypeError(f"{name} must be a gymnasium.Env{hint}, got {type(env).__name__}")


def _scalar(value):
    """A 0-d numpy array or a one-element torch tensor as its Python number (a bool stays a
    bool, and is refused); anything else as it is."""
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:
        return value.item()
    return value


def _interval(low, high, low_open, high_open) -> str:
    if high is None:
        return f"{'>' if low_open else '>='} {low}"
    if low is None:
        return f"{'<' if high_open else '<='} {high}"
    return f"in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"


def jsonable(obj):
    """obj as plain JSON data (what json.dumps cannot write, by its repr)."""
    return json.loads(json.dumps(obj, default=repr))
