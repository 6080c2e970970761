"""Any Gymnasium environment whose state can be set becomes a ``reach.BlackBox``."""

from __future__ import annotations

import copy
import pickle
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import gymnasium as gym
import numpy as np
import torch

__all__ = ["EnvBlackBox"]

SetState = Callable[[gym.Env, np.ndarray], None]
GetState = Callable[[gym.Env], np.ndarray]


def _reset_to(env: gym.Env, x: np.ndarray) -> None:
    env.reset(options={"state": x})


def _read_state(env: gym.Env) -> np.ndarray:
    return env.state


class EnvBlackBox:
    """Transitions of a Gymnasium env from arbitrary states, batched.

    Two paths give the same transitions:

    - ``simulate``: the env offers ``simulate(x, u, dt)`` on torch tensors (the
      bicycle does); one batched call, on any device, dt defaulting to the env's
      ``sim_dt``.
    - ``copies``: a copy of the unwrapped env is put in each state with
      ``set_state``, stepped once with the control, and read back with
      ``get_state``. dt is the env's step, ``env.unwrapped.dt``. The default hooks
      use ``reset(options={"state": x})`` and ``env.unwrapped.state``; envs that
      take neither (Gymnasium's own ``Pendulum-v1``, say) pass their own:

      >>> import gymnasium as gym, numpy as np
      >>> def set_state(e, x):
      ...     e.reset()
      ...     e.state = np.array(x)
      >>> box = EnvBlackBox(gym.make("Pendulum-v1"), set_state=set_state,
      ...                   get_state=lambda e: e.state)
      >>> box.state_dim, box.control_dim, box.dt
      (2, 1, 0.05)

    Controls are cast to the action space's dtype on the copies path, exactly
    what an agent's action would be; states travel as float64.

    ``workers`` > 1 spreads a batch on the copies path over that many worker
    processes, each with its own copy of the env (for simulators that step one
    state at a time, MuJoCo's): the same transitions, every core busy. The hooks
    must then be module-level functions (they travel to the workers by pickle,
    inside this process's own pipes); ``close()`` ends the workers.
    """

    def __init__(self, env: gym.Env, *, dt: float | None = None, path: str = "auto",
                 set_state: SetState | None = None, get_state: GetState | None = None, workers: int = 1) -> None:
        if path not in ("auto", "simulate", "copies"):
            raise ValueError(f"path must be 'auto', 'simulate' or 'copies', got {path!r}")
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"EnvBlackBox needs a 1-D Box action space (the control box), got {space}")
        self.env = env
        self.control_dim = int(space.shape[0])
        self._action_dtype = space.dtype
        base = env.unwrapped
        hooks = set_state is not None or get_state is not None
        if path == "auto":
            path = "simulate" if hasattr(base, "simulate") and not hooks else "copies"
        self.path = path
        if path == "simulate":
            if not hasattr(base, "simulate"):
                raise ValueError(f"{type(base).__name__} has no simulate(x, u, dt); use path='copies'")
            self.dt = _step_length(base, dt if dt is not None else getattr(base, "sim_dt", None))
            self.state_dim = len(np.asarray(base.state).reshape(-1))
            self._copy = None
        else:
            self._set = set_state or _reset_to
            self._get = get_state or _read_state
            self._copy = _copy_env(env)
            self._copy.reset(seed=0)
            env_dt = getattr(self._copy, "dt", None)
            if dt is not None and env_dt is not None and abs(dt - env_dt) > 1e-12:
                raise ValueError(f"the env steps {env_dt} s at a time; on the copies path dt cannot be {dt}")
            self.dt = _step_length(base, env_dt if env_dt is not None else dt)
            self.state_dim = len(np.asarray(self._get(self._copy), dtype=np.float64).reshape(-1))
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers) if path == "copies" else 1
        self._pool: ProcessPoolExecutor | None = None

    def step(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, float]:
        """x: [B, n], u: [B, m] -> (x_next [B, n] in x's dtype and device, dt [s])."""
        if self.path == "simulate":
            return self.env.unwrapped.simulate(x, u.to(x.dtype), self.dt), self.dt
        xs = x.detach().cpu().to(torch.float64).numpy()
        us = u.detach().cpu().numpy().astype(self._action_dtype)
        if self.workers > 1 and len(xs) >= 2 * self.workers:
            out = self._pool_step(xs, us)
        else:
            out = _step_copies(self._copy, self._set, self._get, xs, us)
        return torch.from_numpy(out).to(device=x.device, dtype=x.dtype), self.dt

    def _pool_step(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        if self._pool is None:
            payload = pickle.dumps((self._copy, self._set, self._get))
            self._pool = ProcessPoolExecutor(self.workers, mp_context=get_context("spawn"), initializer=_pool_init,
                                             initargs=(payload,))
        parts = np.array_split(np.arange(len(xs)), 4 * self.workers)
        return np.concatenate(list(self._pool.map(_pool_step, [(xs[i], us[i]) for i in parts if len(i)])))

    def close(self) -> None:
        """End the worker processes (a later batch starts new ones)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_pool"] = None  # a copy of the black box starts its own workers
        return state


    def step_one(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One transition from one state, in numpy: x [n], u [m] -> x_next [n] (float64).

        On the simulate path a single numpy state takes the env's scalar code,
        some 20 times faster than a batch of one through torch.
        """
        x = np.asarray(x, dtype=np.float64)
        if self.path == "simulate":
            return np.asarray(self.env.unwrapped.simulate(x, np.asarray(u, dtype=np.float64), self.dt))
        self._set(self._copy, x.copy())
        self._copy.step(np.asarray(u).astype(self._action_dtype))
        return np.asarray(self._get(self._copy), dtype=np.float64).reshape(-1)


def _step_copies(env, set_state, get_state, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
    out = np.empty_like(xs)
    for i in range(xs.shape[0]):
        set_state(env, xs[i].copy())
        env.step(us[i])
        out[i] = np.asarray(get_state(env), dtype=np.float64).reshape(-1)
    return out


_WORKER: tuple | None = None


def _pool_init(payload: bytes) -> None:
    global _WORKER
    _WORKER = pickle.loads(payload)


def _pool_step(args) -> np.ndarray:
    return _step_copies(*_WORKER, *args)


def _copy_env(env: gym.Env) -> gym.Env:
    """An independent unwrapped copy of env (deepcopy, else a fresh make from its spec)."""
    try:
        return copy.deepcopy(env.unwrapped)
    except Exception:  # noqa: BLE001 - some simulators cannot be deep-copied
        if env.spec is None:
            raise ValueError("cannot copy this env: deepcopy failed and it has no spec to make it again") from None
        return gym.make(env.spec).unwrapped


def _step_length(base, dt: float | None) -> float:
    if dt is None:
        raise ValueError(f"{type(base).__name__} states no step length (no sim_dt or dt attribute); pass dt=")
    if not dt > 0:
        raise ValueError(f"the black-box step must be positive, got dt={dt}")
    return float(dt)
