"""The obstacle course the bicycle and the slip-wheel car drive: a disc obstacle at the origin, a
goal to the east, an arena whose edge ends the episode. ``CourseEnv`` holds what the two envs
share (state, reset, the task's reward and info, checked inputs, rendering); each env supplies its
dynamics, its state's range and its random start."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from envs._render import course
from envs._task import safety_info


class CourseEnv(gym.Env):
    """A subclass sets, besides Gymnasium's spaces and ``self._state``:

    OBSTACLE_RADIUS, ARENA: the course [m]; HEADING: the state's heading axis;
    STATE_TEXT, ACTION_TEXT: the names in error messages ("(px, py, v, phi, delta)");
    control_low, control_high: the float64 control box actions are clipped to;
    goal, goal_radius, terminate_on_failure; body_length [m] for the picture;
    _margin(x), _seek(state, goal): the module's failure margin and goal seeker;
    _check_range(x): raise where a finite state lies outside the system's range;
    _random_start(rng): a state for a reset without options.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    @property
    def state(self) -> np.ndarray:
        """The current state, a float64 copy."""
        return self._state.copy()

    def failure_margin(self, x):
        """l(x) for x [..., n], numpy or torch: the distance to the obstacle's edge."""
        return self._margin(x)

    def goal_seeking_action(self) -> np.ndarray:
        """The obstacle-blind task policy at the current state."""
        return self._seek(self._state, self.goal)

    def render(self):
        """render_mode="rgb_array": the course from above as [256, 256, 3] uint8; else None."""
        if self.render_mode != "rgb_array":
            return None
        x = self._state
        return course(self.ARENA, self.OBSTACLE_RADIUS, self.goal, self.goal_radius, x[0], x[1], x[self.HEADING],
                      self.body_length)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and options.get("state") is not None:
            self._state = self._checked_state(options["state"])
        else:
            self._state = self._random_start(self.np_random)
        return self._obs(), safety_info(float(self._margin(self._state)), False)

    def _outcome(self, before: float, lowest: float):
        """The step's reward, termination and info, once ``self._state`` holds its end: ``before``
        the distance to the goal at its start, ``lowest`` the smallest l over it."""
        failed = lowest <= 0.0
        reached = self._goal_distance() <= self.goal_radius
        out = max(abs(self._state[0]), abs(self._state[1])) > self.ARENA
        reward = before - self._goal_distance() - 0.01 + (10.0 if reached else 0.0)
        terminated = reached or out or (failed and self.terminate_on_failure)
        info = safety_info(lowest, failed)
        info.update(goal_reached=reached, out_of_arena=out)
        return self._obs(), float(reward), bool(terminated), False, info

    def _goal_distance(self) -> float:
        return math.hypot(self._state[0] - self.goal[0], self._state[1] - self.goal[1])

    def _checked_state(self, x) -> np.ndarray:
        x = np.array(x, dtype=np.float64).reshape(-1)
        n = len(self._state)
        if x.shape != (n,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state must be {n} finite numbers {self.STATE_TEXT}, got {x!r}")
        self._check_range(x)
        x[self.HEADING] = (x[self.HEADING] + math.pi) % (2 * math.pi) - math.pi
        return x

    def _checked_action(self, action) -> tuple[float, float]:
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"action must be 2 finite numbers {self.ACTION_TEXT}, got {action!r}")
        u = np.clip(u, self.control_low, self.control_high)
        return float(u[0]), float(u[1])
