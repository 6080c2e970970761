"""Any Gymnasium env, given the package's capabilities (``safe_gym.contract``) by a few functions.

``adapt(env, state=..., set_state=..., failure_margin=..., state_low=..., state_high=...,
horizon=...)`` returns an env (``AdaptedEnv``) that is its own ``unwrapped``: everything in the
package that reads an env (``compute_certificate``, ``SafetyFilterWrapper``, ``evaluate``,
``Certificate.load``, the CLI) reads the adapted one, and a ``gym.register`` entry point that
returns it makes ``gym.make`` and SB3's VecEnv factories give the same env every time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

__all__ = ["AdaptedEnv", "adapt"]


class AdaptedEnv(gym.Env):
    """``env`` with a readable and settable state, a failure margin, a box and a step length.

    The functions see the inner env's ``unwrapped`` object and numpy arrays only:

    state(e) -> [n]:             the state now (any numbers; read as float64).
    set_state(e, x) -> obs|None: put e in state x (float64 [n]); called after ``env.reset()``
                                 (so the episode's own bookkeeping starts afresh), it returns
                                 the observation of x, or None where ``observe`` gives it.
    failure_margin(x) -> [B]:    l of a batch x [B, n] (numpy float64); <= 0 is failure.
    simulate(x, u, dt) -> [B, n]: optional, a batched simulator on numpy (x [B, n] float64,
                                 u [B, m]): the fast path of the black box; ``sim_dt`` its
                                 smallest step (default ``dt``).
    observe(e) -> obs:           optional, the observation of e's current state.

    state_low, state_high: the analysis box [n]; horizon [s]; dt: seconds per env step
    (default: the env's own ``dt``); periodic_dims, state_names: as ``problem_from_env``.
    filter_preset: the filter's rules for this env where its defaults do not suffice
    ({"admit": Lookahead(depth=10)}: ``SafetyFilterWrapper(env, cert)`` then applies them, as
    it applies a registered env's preset; explicit rules still win).

    ``reset(options={"state": x})`` starts an episode from x; ``step`` adds
    ``info["failure_margin"]`` (l of the state after the step), ``info["failure"]`` (l <= 0,
    where the env reports no failure of its own) and ``info["cost"]`` (Safety-Gymnasium's).
    A goal env's ``compute_reward`` is passed on (SB3's HER reads it).
    """

    def __init__(self, env: gym.Env, *, state: Callable, set_state: Callable, failure_margin: Callable,
                 state_low: Sequence[float], state_high: Sequence[float], horizon: float, dt: float | None = None,
                 periodic_dims: Sequence[int] = (), state_names: Sequence[str] | None = None,
                 simulate: Callable | None = None, sim_dt: float | None = None, observe: Callable | None = None,
                 filter_preset: dict | None = None):
        if not isinstance(env, gym.Env):
            raise TypeError(f"adapt() takes a gymnasium.Env, got {type(env).__name__}")
        for name, fn in (("state", state), ("set_state", set_state), ("failure_margin", failure_margin)):
            if not callable(fn):
                raise TypeError(f"adapt(): {name} must be a function, got {fn!r}")
        self.env, self._state, self._set, self._margin, self._observe = env, state, set_state, failure_margin, observe
        self.state_low, self.state_high = _box(state_low, state_high)
        self.horizon = _positive("horizon", horizon)
        own_dt = getattr(env.unwrapped, "dt", None)
        if dt is None and own_dt is None:
            raise ValueError(f"adapt(): {type(env.unwrapped).__name__} states no step length: pass dt= (seconds "
                             "per env step)")
        self.dt = _positive("dt", dt if dt is not None else own_dt)
        n = len(self.state_low)
        self.periodic_dims = tuple(int(d) for d in periodic_dims)
        if any(not 0 <= d < n for d in self.periodic_dims):
            raise ValueError(f"adapt(): periodic_dims {self.periodic_dims} are not axes of a {n}-D state")
        self.state_names = None if state_names is None else tuple(state_names)
        if self.state_names is not None and len(self.state_names) != n:
            raise ValueError(f"adapt(): {len(self.state_names)} state_names for a {n}-D state")
        if simulate is not None:  # only then: the package takes an env's simulate as its batched simulator
            self._simulate, self.sim_dt = simulate, _positive("sim_dt", sim_dt if sim_dt is not None else self.dt)
            self.simulate = self._simulated
        self.filter_preset = _rules(filter_preset)
        if hasattr(env.unwrapped, "compute_reward"):
            self.compute_reward = env.unwrapped.compute_reward
        self.action_space, self.observation_space = env.action_space, env.observation_space
        self.metadata, self.render_mode = env.metadata, env.render_mode

    # -- the capabilities -------------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        x = np.array(self._state(self.env.unwrapped), dtype=np.float64).reshape(-1)
        if x.shape != self.state_low.shape:
            raise ValueError(f"state() gave {x.size} numbers; the box adapt() was given has {self.state_low.size}")
        return x

    def failure_margin(self, x):
        """l(x) for a batch [B, n] (or one state [n]), numpy or torch, in x's type."""
        if isinstance(x, torch.Tensor):
            return torch.as_tensor(self._margin_numpy(x.detach().cpu().double().numpy()), dtype=x.dtype,
                                   device=x.device)
        return self._margin_numpy(np.asarray(x, dtype=np.float64))

    def _margin_numpy(self, x: np.ndarray) -> np.ndarray:
        one = x.ndim == 1
        batch = x[None] if one else x.reshape(-1, x.shape[-1])
        out = np.asarray(self._margin(batch), dtype=np.float64)
        if out.shape != (len(batch),):
            raise ValueError(f"failure_margin() maps [B, n] states to [B] margins; for B = {len(batch)} it gave "
                             f"shape {out.shape}")
        return out[0] if one else out.reshape(x.shape[:-1])

    def _simulated(self, x, u, dt: float):
        if isinstance(x, torch.Tensor):
            out = self._simulate(x.detach().cpu().double().numpy(), u.detach().cpu().numpy(), dt)
            return torch.as_tensor(np.asarray(out, dtype=np.float64), dtype=x.dtype, device=x.device)
        one = np.ndim(x) == 1
        out = np.asarray(self._simulate(np.atleast_2d(np.asarray(x, dtype=np.float64)), np.atleast_2d(u), dt),
                         dtype=np.float64)
        return out[0] if one else out

    # -- the env ------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        x = options.pop("state", None)
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, options=options or None)
        if x is not None:
            x = np.asarray(x, dtype=np.float64).reshape(-1)
            if x.shape != self.state_low.shape or not np.isfinite(x).all():
                raise ValueError(f"reset(options={{'state': x}}): x must be {len(self.state_low)} finite numbers, "
                                 f"got {x.tolist()}")
            given = self._set(self.env.unwrapped, x.copy())
            obs = given if given is not None else self._observed()
        return obs, info

    def _observed(self):
        if self._observe is None:
            raise ValueError("reset(options={'state': x}): set_state() returned no observation and adapt() was "
                             "given no observe(); return the observation from set_state, or pass observe=")
        return self._observe(self.env.unwrapped)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        margin = float(self._margin_numpy(self.state[None])[0])
        info = dict(info, failure_margin=margin)
        info.setdefault("failure", margin <= 0.0)
        info.setdefault("cost", 1.0 if info["failure"] else 0.0)
        return obs, reward, terminated, truncated, info

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()

    def __repr__(self) -> str:
        return f"AdaptedEnv({self.env})"


def adapt(env: gym.Env, **functions) -> AdaptedEnv:
    """``AdaptedEnv(env, **functions)``: see there (and docs/envs.md)."""
    return AdaptedEnv(env, **functions)


def _rules(rules: dict | None) -> dict | None:
    if rules is None:
        return None
    if not isinstance(rules, dict) or not set(rules) <= {"admit", "intervene", "outside"}:
        raise ValueError(f"adapt(): filter_preset is a dict of the filter's rules (admit=, intervene=, outside=), "
                         f"got {rules!r}")
    return dict(rules)


def _box(low, high) -> tuple[np.ndarray, np.ndarray]:
    low, high = np.asarray(low, dtype=np.float64).reshape(-1), np.asarray(high, dtype=np.float64).reshape(-1)
    if low.shape != high.shape or not len(low) or not (np.isfinite(low).all() and np.isfinite(high).all()) \
            or (low >= high).any():
        raise ValueError(f"adapt(): state_low {low.tolist()} and state_high {high.tolist()} must be finite, of one "
                         "length, low < high on every axis")
    return low, high


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"adapt(): {name} must be a positive number of seconds, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"adapt(): {name} must be a positive number of seconds, got {value!r}")
    return v
