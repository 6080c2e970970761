"""The paper's 5-D kinematic bicycle as a Gymnasium environment.

State x = (px, py, v, phi, delta): position [m], speed [m/s], heading [rad],
steering angle [rad]. Controls u = (a, omega): acceleration [m/s^2] and
steering rate [rad/s], each in [-2, 2]. With wheelbase L = 1:

    px' = v cos(phi),  py' = v sin(phi),  v' = a,  phi' = (v / L) tan(delta),  delta' = omega.

The simulator is forward Euler with step ``sim_dt`` = 0.001 s (the paper's
black-box step), heading wrapped into [-pi, pi). The vehicle's envelope is the
paper's analysis box: speed in [0, 5] m/s (it brakes to a stop and does not
reverse), steering lock at +-pi/6. A certificate on that box then covers every
speed and steering angle the vehicle can reach, so a safety filter never meets a
state its value function knows nothing about (only the position can leave the
box, and leaving the arena ends the episode). The price: on the faces of the box
a black-box step saturates (braking at v = 0 leaves v at 0), where the paper's
unconstrained equations above would leave the box. ``envelope="paper"`` widens
the limits to v in [-1, 6], |delta| <= pi/3, strictly outside the box, so that
from any state in it one black-box step follows the equations exactly: the
system the paper's ground truth solves (benchmarks against hj_reachability).

Failure set: the disc of radius 2.5 at the origin, l(x) = |(px, py)| - 2.5.
Task: drive from the west side of the obstacle to the goal at (4, 0).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from gymnasium import spaces

from envs._array import columns, ops_for, stack_last
from envs._course import CourseEnv
from envs._render import check_mode
from envs._task import substeps

__all__ = ["BicycleEnv", "dynamics", "drift", "goal_seeking_action", "input_matrix", "simulate", "failure_margin"]

STATE_NAMES = ("px", "py", "v", "phi", "delta")
CONTROL_NAMES = ("a", "omega")
STATE_LOW = (-5.0, -5.0, 0.0, -math.pi, -math.pi / 6)
STATE_HIGH = (5.0, 5.0, 5.0, math.pi, math.pi / 6)
CONTROL_LIMIT = 2.0
WHEELBASE = 1.0
OBSTACLE_RADIUS = 2.5
HORIZON = 2.0
SIM_DT = 0.001
# The vehicle's limits (speed range, steering lock) for each envelope (see above).
ENVELOPES = {"box": ((0.0, 5.0), math.pi / 6), "paper": ((-1.0, 6.0), math.pi / 3)}
SPEED_RANGE, STEERING_LOCK = ENVELOPES["box"]
ARENA = 5.0  # |px|, |py| beyond this end the episode
POSITION_LIMIT = 10.0  # states (and observations) keep |px|, |py| within this


def _derivatives(v, phi, delta, a, omega, ops, wheelbase):
    """The right-hand side, column by column, for any array type."""
    return (*_velocity(v, phi, ops), a, _turn_rate(v, delta, ops, wheelbase), omega)


def _velocity(v, phi, ops):
    """(px', py') = v (cos phi, sin phi)."""
    return v * ops.cos(phi), v * ops.sin(phi)


def _turn_rate(v, delta, ops, wheelbase):
    """phi' = v tan(delta) / L."""
    return v * ops.tan(delta) / wheelbase


def _euler(cols, a, omega, h, ops, wheelbase, speed_range=SPEED_RANGE, steering_lock=STEERING_LOCK):
    """One Euler step of length h on the 5 state columns, with the vehicle's limits."""
    px, py, v, phi, delta = cols
    dpx, dpy, dv, dphi, ddelta = _derivatives(v, phi, delta, a, omega, ops, wheelbase)
    return [
        px + h * dpx,
        py + h * dpy,
        ops.clip(v + h * dv, *speed_range),
        (phi + h * dphi + math.pi) % (2 * math.pi) - math.pi,
        ops.clip(delta + h * ddelta, -steering_lock, steering_lock),
    ]


def _euler_run(cols, a, omega, h, steps, wheelbase, speed_range, steering_lock):
    """``steps`` of ``_euler`` on Python floats, fused into one loop: the same numbers, some ten
    times faster (the env's step and the filter's one-state predictions run it). Clamps are
    comparisons and l's square root is taken once, of the smallest squared distance (the root
    is monotone), because builtin calls dominate a loop this short. Returns (columns, the
    smallest l after each step)."""
    px, py, v, phi, delta = cols
    lo, hi = speed_range
    cos, sin, tan, pi, two_pi = math.cos, math.sin, math.tan, math.pi, 2 * math.pi
    dv, ddelta, right = h * a, h * omega, -steering_lock
    nearest = math.inf  # the smallest px^2 + py^2
    for _ in range(steps):
        dpx, dpy, dphi = v * cos(phi), v * sin(phi), v * tan(delta) / wheelbase
        px += h * dpx
        py += h * dpy
        v += dv
        if v < lo:
            v = lo
        elif v > hi:
            v = hi
        phi = (phi + h * dphi + pi) % two_pi - pi
        delta += ddelta
        if delta < right:
            delta = right
        elif delta > steering_lock:
            delta = steering_lock
        square = px * px + py * py
        if square < nearest:
            nearest = square
    return [px, py, v, phi, delta], nearest ** 0.5 - OBSTACLE_RADIUS


def dynamics(x, u, wheelbase: float = WHEELBASE):
    """f(x, u): x [..., 5], u [..., 2] (torch or numpy) -> [..., 5]."""
    _, _, v, phi, delta = columns(x)
    a, omega = columns(u)
    return stack_last(list(_derivatives(v, phi, delta, a, omega, ops_for(x), wheelbase)), x)


def drift(x: torch.Tensor, wheelbase: float = WHEELBASE) -> torch.Tensor:
    """f0(x) = f(x, 0): [B, 5] -> [B, 5] (white-box reference only)."""
    return dynamics(x, torch.zeros(*x.shape[:-1], 2, dtype=x.dtype, device=x.device), wheelbase)


def input_matrix(x: torch.Tensor, wheelbase: float = WHEELBASE) -> torch.Tensor:
    """G(x) with f = f0 + G u: [B, 5] -> [B, 5, 2], read off f column by column."""
    f0 = drift(x, wheelbase)
    eye = torch.eye(2, dtype=x.dtype, device=x.device)
    return torch.stack([dynamics(x, eye[j].expand(*x.shape[:-1], 2), wheelbase) - f0 for j in range(2)], -1)


def simulate(x, u, dt: float, sim_dt: float = SIM_DT, wheelbase: float = WHEELBASE, envelope: str = "box"):
    """The batched black box: the state dt seconds later under constant u.

    x: [B, 5], u: [B, 2] (torch, any float dtype and device; or numpy, where a
    single state [5] with u [2] runs as fast scalar code and a batch [B, 5] takes
    every step at once, ``_euler_batch``); dt must be a whole number of ``sim_dt``
    steps. Returns x's type, shape and dtype.
    """
    steps = substeps(dt, sim_dt)
    limits = _envelope(envelope)
    if isinstance(x, np.ndarray) and x.ndim == 2:
        return _euler_batch(x, np.asarray(u, dtype=np.float64), steps, sim_dt, wheelbase, *limits)
    if isinstance(x, np.ndarray) and x.ndim == 1 and x.dtype == np.float64:
        a, omega = (float(c) for c in np.asarray(u, dtype=np.float64).reshape(2))
        return np.array(_euler_run(x.tolist(), a, omega, sim_dt, steps, wheelbase, *limits)[0])
    cols = columns(x)
    a, omega = columns(u)
    ops = ops_for(cols[0])
    for _ in range(steps):
        cols = _euler(cols, a, omega, sim_dt, ops, wheelbase, *limits)
    return stack_last(cols, x)


def _euler_batch(x: np.ndarray, u: np.ndarray, steps: int, h: float, wheelbase: float, speed_range, steering_lock):
    """``steps`` Euler steps of a numpy batch [B, 5] under u [B, 2], all steps at once.

    Speed and steering do not depend on the rest of the state, so under a constant
    control their whole sequences are known at once (clipped: with a constant sign of
    change, clipping each step and clipping the line agree); the heading is then a
    running sum of its rates, and the position a sum (``_euler_path``). The loop's numbers
    to rounding (the heading is wrapped once, at the end, not every step; tested to 1e-12).
    A batch of candidate controls for the safety filter: some 30 times faster than the loop.
    """
    return _euler_path(x, u, steps, h, wheelbase, speed_range, steering_lock, [steps])[:, 0]


def _euler_path(x: np.ndarray, u: np.ndarray, steps: int, h: float, wheelbase: float, speed_range, steering_lock,
                at) -> np.ndarray:
    """``_euler_batch``'s running sums over ``steps``, read after the steps listed in ``at``:
    [B, len(at), 5] (a control held for several periods in one call).

    Step by step only while the speed or the steering still changes (``_ramp``); from then on
    the heading grows by the same angle c each step, so the position's Euler sums are sums of
    cosines and sines of an arithmetic sequence, read in closed form at the steps asked for:
    sum_{j<m} cos(a + j c) = cos(a + (m - 1) c / 2) sin(m c / 2) / sin(c / 2). The same numbers
    to rounding (tested against the step-by-step loop over 4,000 steps), and the safety
    filter's 4 s hold costs what its quarter-second steering ramp does."""
    def running(start, increments):  # [B, ramp + 1]: start, then the sum after each step
        return np.cumsum(np.concatenate([start[:, None], increments], 1), 1)

    at = np.asarray(at)
    ramp = _ramp(x, u, int(at.max()), h, speed_range, steering_lock)
    ops, taken, (low, high) = ops_for(x), np.arange(ramp + 1), speed_range
    # Speed and steering change linearly until their limits: start + k h rate (the loop's sums
    # to the last bits, and two running sums fewer, the slowest numpy calls here).
    v = np.minimum(np.maximum(x[:, 2:3] + (h * u[:, :1]) * taken, low), high)
    delta = np.minimum(np.maximum(x[:, 4:5] + (h * u[:, 1:]) * taken, -steering_lock), steering_lock)
    phi = running(x[:, 3], h * _turn_rate(v[:, :-1], delta[:, :-1], ops, wheelbase))
    # v (cos, sin) from one tangent of the half angle: numpy's float64 cos and sin each cost
    # some five times its tan (they have no vector code on most CPUs); the same to 2 ulp.
    half = np.tan(0.5 * phi[:, :-1])
    scale = v[:, :-1] / (1.0 + half * half)
    cols = [running(x[:, 0], h * (1.0 - half * half) * scale), running(x[:, 1], h * 2.0 * half * scale), v, phi, delta]
    out = np.stack([c[:, np.minimum(at, ramp)] for c in cols], axis=-1)  # past the ramp: from its end, below
    tail = at > ramp
    if tail.any():
        m = (at[tail] - ramp).astype(np.float64)
        px, py, speed, heading, steer = (c[:, -1:] for c in cols)  # [B, 1] each: the ramp's end
        turn = h * _turn_rate(speed, steer, ops, wheelbase)  # the heading's step from then on
        half = turn / 2
        safe = np.where(turn == 0, 1.0, half)  # straight on: m equal terms, no 0 / 0
        count = np.where(turn == 0, m, np.sin(m * safe) / np.sin(safe))  # the sums' m terms, weighted
        middle = heading + (m - 1) * half
        out[:, tail, 0] = px + h * speed * count * np.cos(middle)
        out[:, tail, 1] = py + h * speed * count * np.sin(middle)
        out[:, tail, 3] = heading + m * turn
    out[..., 3] = (out[..., 3] + math.pi) % (2 * math.pi) - math.pi
    return out


def _ramp(x: np.ndarray, u: np.ndarray, steps: int, h: float, speed_range, steering_lock) -> int:
    """Steps (``steps`` at most) after which no row's speed or steering changes any more: each
    stays where it is (a zero rate) or at the limit its rate runs into; two steps more for the
    rounding of the loop's sums. A NaN or an endless ramp: all ``steps``."""
    rate = h * u
    moving = rate != 0
    if not moving.any():
        return 0
    limit = np.where(rate > 0, [speed_range[1], steering_lock], [speed_range[0], -steering_lock])
    k = (limit[moving] - x[:, [2, 4]][moving]) / rate[moving]
    longest = float(k.max())
    return steps if not math.isfinite(longest) else int(min(steps, max(0, math.ceil(longest) + 2)))


def simulate_held(x: np.ndarray, u: np.ndarray, dt: float, periods: int, sim_dt: float = SIM_DT,
                  wheelbase: float = WHEELBASE, envelope: str = "box") -> np.ndarray:
    """The states after each of ``periods`` periods of dt under constant u: x [B, 5], u [B, 2]
    (numpy) -> [periods, B, 5], the same as ``simulate`` called ``periods`` times but in one
    batch of running sums (the filter judges a hold at every period's end)."""
    if isinstance(periods, bool) or int(periods) != periods or periods < 1:
        raise ValueError(f"periods must be a whole number >= 1, got {periods!r}")
    steps = substeps(dt, sim_dt)
    path = _euler_path(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64), steps * int(periods), sim_dt,
                       wheelbase, *_envelope(envelope), [steps * (k + 1) for k in range(int(periods))])
    return path.transpose(1, 0, 2)


def goal_seeking_action(state, goal=(4.0, 0.0), cruise_speed: float = 2.0):
    """A task policy that ignores the obstacle: steer the heading at the goal, hold a cruise speed.

    state: [5] (px, py, v, phi, delta) -> action [2] (a, omega) in [-2, 2], float32.
    A proportional law on the heading error sets the steering angle it wants;
    omega drives delta towards it, a drives v towards ``cruise_speed``.
    """
    px, py, v, phi, delta = (float(s) for s in state)
    heading_error = (math.atan2(goal[1] - py, goal[0] - px) - phi + math.pi) % (2 * math.pi) - math.pi
    delta_wanted = max(-math.pi / 6, min(math.pi / 6, 1.5 * heading_error))
    omega = max(-CONTROL_LIMIT, min(CONTROL_LIMIT, 8.0 * (delta_wanted - delta)))
    a = max(-CONTROL_LIMIT, min(CONTROL_LIMIT, 2.0 * (cruise_speed - v)))
    return np.array([a, omega], dtype=np.float32)


def failure_margin(x):
    """l(x) = |(px, py)| - 2.5: [..., 5] (numpy or torch) -> [...]; <= 0 is failure."""
    return _margin(x[..., 0], x[..., 1])


def _margin(px, py):
    return (px ** 2 + py ** 2) ** 0.5 - OBSTACLE_RADIUS


def _envelope(name: str):
    if name not in ENVELOPES:
        raise ValueError(f"envelope must be one of {sorted(ENVELOPES)}, got {name!r}")
    return ENVELOPES[name]


class BicycleEnv(CourseEnv):
    """Drive a kinematic bicycle past a disc obstacle to a goal.

    Observation: the state (px, py, v, phi, delta) as float32. Action: (a, omega)
    in [-2, 2]^2, clipped to the box; NaN raises. Each step holds the action for
    ``control_dt`` seconds (``control_dt / sim_dt`` Euler steps).

    Reward: progress towards the goal [m] each step, minus 0.01 per step, plus 10
    on reaching it. ``info``: ``cost`` = 1.0 if the vehicle was inside the failure
    set at any instant of the step (Safety-Gymnasium's convention), ``failure``,
    ``failure_margin`` (the smallest l over the step), ``goal_reached``,
    ``out_of_arena``. The episode terminates at the goal, on leaving the arena
    |px|, |py| <= 5, and on failure unless ``terminate_on_failure=False``.
    Observations stay within |px|, |py| <= 10, the vehicle's speed range and
    steering lock, and a heading in [-pi, pi].

    ``reset(options={"state": x})`` starts from x; ``unwrapped.state`` reads it back.
    ``envelope``: "box" (default; speed and steering limits = the analysis box) or
    "paper" (wider limits, the paper's equations hold everywhere in the box).

    >>> import gymnasium as gym, safe_gym
    >>> env = gym.make("safe_gym/Bicycle-v0")
    >>> obs, info = env.reset(seed=0, options={"state": [-4.0, 0.0, 1.0, 0.0, 0.0]})
    >>> obs.round(3).tolist()
    [-4.0, 0.0, 1.0, 0.0, 0.0]
    >>> obs, reward, terminated, truncated, info = env.step([2.0, 0.0])
    >>> round(float(obs[0]), 3), round(float(obs[2]), 3), info["cost"]
    (-3.948, 1.1, 0.0)
    """

    # The safety problem, as plain data (see DESIGN.md).
    state_names = STATE_NAMES
    control_names = CONTROL_NAMES
    state_low = np.array(STATE_LOW)
    state_high = np.array(STATE_HIGH)
    periodic_dims = (3,)
    horizon = HORIZON
    # compute_certificate's sizes: a grid finer in position and heading than 11^5 and the paper's
    # 300,000 verification rollouts. A car going round the obstacle needs V accurate and delta
    # low (bench/pursuit_liveness.py: 28 % goals on 11^5 with 30,000, 84 % with these).
    grid_shape = (21, 21, 11, 21, 7)
    verify_samples = 300_000
    # The course (envs._course.CourseEnv).
    OBSTACLE_RADIUS, ARENA, HEADING = OBSTACLE_RADIUS, ARENA, 3
    STATE_TEXT, ACTION_TEXT = "(px, py, v, phi, delta)", "(a, omega)"
    control_low, control_high = np.full(2, -CONTROL_LIMIT), np.full(2, CONTROL_LIMIT)
    _margin, _seek = staticmethod(failure_margin), staticmethod(goal_seeking_action)

    def __init__(self, control_dt: float = 0.05, sim_dt: float = SIM_DT, wheelbase: float = WHEELBASE,
                 goal: tuple[float, float] = (4.0, 0.0), goal_radius: float = 0.5,
                 terminate_on_failure: bool = True, envelope: str = "box", render_mode: str | None = None) -> None:
        self.render_mode = check_mode("BicycleEnv", render_mode, self.metadata["render_modes"])
        if not (sim_dt > 0 and wheelbase > 0 and goal_radius > 0):
            raise ValueError("sim_dt, wheelbase and goal_radius must be positive")
        self._steps_per_action = substeps(control_dt, sim_dt)
        self.envelope = envelope
        self.speed_range, self.steering_lock = _envelope(envelope)
        self.dt = float(control_dt)
        self.sim_dt = float(sim_dt)
        self.wheelbase = self.body_length = float(wheelbase)
        self.goal = (float(goal[0]), float(goal[1]))
        self.goal_radius = float(goal_radius)
        self.terminate_on_failure = bool(terminate_on_failure)
        self.action_space = spaces.Box(-CONTROL_LIMIT, CONTROL_LIMIT, shape=(2,), dtype=np.float32)
        lim = POSITION_LIMIT
        self.observation_space = spaces.Box(
            low=np.array([-lim, -lim, self.speed_range[0], -math.pi, -self.steering_lock], dtype=np.float32),
            high=np.array([lim, lim, self.speed_range[1], math.pi, self.steering_lock], dtype=np.float32),
            dtype=np.float32,
        )
        self._state = np.zeros(5)

    # -- the black-box interface -------------------------------------------------

    def simulate(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """Batched transitions: x [B, 5], u [B, 2] -> x after dt seconds."""
        return simulate(x, u, dt, self.sim_dt, self.wheelbase, self.envelope)

    def simulate_held(self, x: np.ndarray, u: np.ndarray, dt: float, periods: int) -> np.ndarray:
        """The states after each of ``periods`` periods of dt under constant u: [periods, B, 5]."""
        return simulate_held(x, u, dt, periods, self.sim_dt, self.wheelbase, self.envelope)

    def drift(self, x: torch.Tensor) -> torch.Tensor:
        """White-box f0(x), for reference solutions only."""
        return drift(x, self.wheelbase)

    def input_matrix(self, x: torch.Tensor) -> torch.Tensor:
        """White-box G(x), for reference solutions only."""
        return input_matrix(x, self.wheelbase)

    # -- gymnasium ---------------------------------------------------------------

    def step(self, action):
        a, omega = self._checked_action(action)
        before = self._goal_distance()
        # Python floats: a scalar loop is ten times faster than numpy on one state.
        cols, lowest = _euler_run(self._state.tolist(), a, omega, self.sim_dt, self._steps_per_action,
                                  self.wheelbase, self.speed_range, self.steering_lock)
        self._state = np.array(cols)
        return self._outcome(before, lowest)

    # -- helpers -----------------------------------------------------------------

    def _obs(self) -> np.ndarray:
        return self._state.astype(np.float32)

    def _check_range(self, x: np.ndarray) -> None:
        speeds, lock = self.speed_range, self.steering_lock
        inside = max(abs(x[0]), abs(x[1])) <= POSITION_LIMIT and speeds[0] <= x[2] <= speeds[1] and abs(x[4]) <= lock
        if not inside:
            raise ValueError(f"state {x.tolist()} is outside the vehicle's range: |px|, |py| <= {POSITION_LIMIT} m, "
                             f"speed in {speeds} m/s, |steering| <= {lock:.4f} rad (envelope {self.envelope!r})")

    def _random_start(self, r) -> np.ndarray:
        return np.array([r.uniform(-4.5, -3.5), r.uniform(-1.5, 1.5), r.uniform(0.5, 1.5),
                         r.uniform(-math.pi / 8, math.pi / 8), 0.0])
