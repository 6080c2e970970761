"""The paper's 6-D slip-wheel car (single track, load transfer, Fiala tyres).

State x = (px, py, phi, Ux, Uy, r): position [m], heading [rad], longitudinal
and lateral body speed [m/s], yaw rate [rad/s]. Controls u = (delta, Fx):
steering angle [rad] in [-pi/10, pi/10] and commanded longitudinal force [N]
in [-18794, 5600]. METHOD.md section 8 has the equations; in short: a 75 kW
power cap, rear-wheel drive and a 60/40 brake split, drag -Cd0 - Cd1 Ux, load
transfer from the longitudinal force, brush (Fiala) lateral forces within
the friction ellipse, and a wheel whose force exceeds mu Fz slides: its force
becomes kinetic friction mu_s Fz against its own velocity (a locked wheel).
Not control-affine: the forces depend on delta through cos, sin and the slip
angle, and the sliding tests switch the model.

The model's edge cases, decided here (METHOD.md 8 (a)-(h)):

(a) Ux -> 0: slip angles divide by Ux and the power cap by Ux too; both use
    max(Ux, UX_MIN) with UX_MIN = 1e-3 m/s, and a sliding wheel's velocity
    norm is floored at 1e-9, so f is finite everywhere in the box (at rest
    included) and for any finite state.
(b) Drag at rest: the equations' drag is -241 N even at Ux = 0, which would
    push a stopped car backwards. ``dynamics`` keeps the equations as
    published (their test vectors hold); the simulator clamps Ux to
    [0, UX_MAX] after every step, as the paper's rollouts do (the car neither
    reverses nor exceeds the analysis box's 12 m/s).
(c) A sliding wheel is locked: its drive or brake force is replaced by
    friction (as published).
(d) Sliding when sqrt(Fx^2 + Fy^2) > mu Fz (the code's test, not the paper's
    squared one; the test vectors come from the code).
(e) Normal loads use the pre-slide forces and ignore Fyf sin(delta) (as published).
(f) Everything is elementwise on columns: any batch shape, torch, numpy or floats.
(g) The 75 kW cap binds only above 13.39 m/s, outside the box; it is kept.
(h) Controls are clipped to the box by the env and by every policy of this
    package (u_psi included), so an unclipped network output never reaches
    the dynamics.

Failure set: the disc of radius 2.5 at the origin; horizon 1.5 s.
Task: from the west, drive to the goal at (10, 0) past the obstacle.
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

__all__ = ["SlipCarEnv", "dynamics", "failure_margin", "goal_seeking_action", "simulate", "sliding"]

STATE_NAMES = ("px", "py", "phi", "Ux", "Uy", "r")
CONTROL_NAMES = ("delta", "Fx")
STATE_LOW = (-15.0, -15.0, -math.pi, 0.0, -2.0, -2.0)
STATE_HIGH = (15.0, 15.0, math.pi, 12.0, 2.0, 2.0)
CONTROL_LOW = (-math.pi / 10, -18794.0)
CONTROL_HIGH = (math.pi / 10, 5600.0)
OBSTACLE_RADIUS = 2.5
HORIZON = 1.5
SIM_DT = 0.001
UX_MIN = 1e-3   # m/s: the floor of Ux in the slip angles and the power cap
UX_MAX = 12.0   # m/s: the simulator's top speed (the analysis box)
ARENA = 15.0

# Vehicle parameters (METHOD.md 8).
MASS, IZZ, CG_HEIGHT, G = 1964.0, 2900.0, 0.47, 9.81
A, B = 1.4978, 1.3722          # CG to front and rear axle [m]
L = A + B
C_F, C_R = 60000 / 1.8, 90000 / 1.8   # cornering stiffness [N/rad]
CD0, CD1 = 241.0, 25.1
MU, MU_S = 0.9, 0.5
POWER = 75000.0


def _forces(ux, uy, r, delta, fx_cmd, ops):
    """Tyre forces before and after the sliding tests, and the tests themselves."""
    ux_floor = ops.maximum(ux, UX_MIN)
    fx = ops.minimum(fx_cmd, POWER / ux_floor)
    fx = ops.where((fx < 0) & (ux <= 0), 0.0 * fx, fx)  # no braking force at rest
    fxf = ops.where(fx >= 0, 0.0 * fx, 0.6 * fx)
    fxr = ops.where(fx >= 0, fx, 0.4 * fx)
    transfer = fxf * ops.cos(delta) + fxr
    fzf = (MASS * G * B - CG_HEIGHT * transfer) / L
    fzr = (MASS * G * A + CG_HEIGHT * transfer) / L
    fyf = _fiala(C_F, ops.atan((uy + A * r) / ux_floor) - delta, fxf, fzf, ops)
    fyr = _fiala(C_R, ops.atan((uy - B * r) / ux_floor), fxr, fzr, ops)
    slide_f = ops.sqrt(fxf * fxf + fyf * fyf) > MU * fzf
    slide_r = ops.sqrt(fxr * fxr + fyr * fyr) > MU * fzr
    # A sliding wheel: kinetic friction against its own velocity (body frame).
    vf_y, vr_y = uy + A * r, uy - B * r
    nf = ops.maximum(ops.sqrt(ux * ux + vf_y * vf_y), 1e-9)
    nr = ops.maximum(ops.sqrt(ux * ux + vr_y * vr_y), 1e-9)
    fxr, fyr = (ops.where(slide_r, -MU_S * fzr * ux / nr, fxr), ops.where(slide_r, -MU_S * fzr * vr_y / nr, fyr))
    front_slid = (-MU_S * fzf * ux / nf, -MU_S * fzf * vf_y / nf)
    return fxf, fyf, front_slid, fxr, fyr, slide_f, slide_r


def _fiala(c, alpha, fx, fz, ops):
    """Brush-model lateral force, without a saturation branch (the sliding test replaces it)."""
    f_max = ops.sqrt(ops.maximum(MU * MU * fz * fz - fx * fx, 1e-5))
    t = ops.tan(alpha)
    gamma = abs(c * t) / (3 * f_max)
    return -c * t * (1 - gamma + gamma * gamma / 3)


def _derivatives(phi, ux, uy, r, delta, fx_cmd, ops):
    fxf, fyf, (fxf_s, fyf_s), fxr, fyr, slide_f, _ = _forces(ux, uy, r, delta, fx_cmd, ops)
    drag = -CD0 - CD1 * ux
    cd, sd = ops.cos(delta), ops.sin(delta)
    # Front rolling: its forces turn with the wheel; front sliding: friction in the body frame.
    fx_front = ops.where(slide_f, fxf_s, fxf * cd - fyf * sd)
    fy_front = ops.where(slide_f, fyf_s, fyf * cd + fxf * sd)
    return (
        ux * ops.cos(phi) - uy * ops.sin(phi),
        ux * ops.sin(phi) + uy * ops.cos(phi),
        r,
        (fx_front + fxr + drag) / MASS + r * uy,
        (fy_front + fyr) / MASS - r * ux,
        (A * fy_front - B * fyr) / IZZ,
    )


def dynamics(x, u):
    """f(x, u): x [..., 6], u [..., 2] (torch, numpy or a single numpy state) -> [..., 6]."""
    _, _, phi, ux, uy, r = columns(x)
    delta, fx = columns(u)
    return stack_last(list(_derivatives(phi, ux, uy, r, delta, fx, ops_for(phi))), x)


def sliding(x, u):
    """(front, rear) sliding flags of the tyre model at (x, u): two [...] bool arrays."""
    _, _, _, ux, uy, r = columns(x)
    delta, fx = columns(u)
    out = _forces(ux, uy, r, delta, fx, ops_for(ux))
    return out[5], out[6]


def _euler(cols, delta, fx, h, ops):
    px, py, phi, ux, uy, r = cols
    d = _derivatives(phi, ux, uy, r, delta, fx, ops)
    return [
        px + h * d[0],
        py + h * d[1],
        (phi + h * d[2] + math.pi) % (2 * math.pi) - math.pi,
        ops.clip(ux + h * d[3], 0.0, UX_MAX),
        uy + h * d[4],
        r + h * d[5],
    ]


def simulate(x, u, dt: float, sim_dt: float = SIM_DT):
    """The batched black box: the state dt seconds later under constant u.

    x: [B, 6], u: [B, 2] (torch or numpy; a single numpy state [6] runs as
    scalar code); forward Euler with step ``sim_dt``, heading wrapped, Ux clamped
    to [0, 12] (see (b) above). Returns x's type, shape and dtype.
    """
    steps = substeps(dt, sim_dt)
    cols = columns(x)
    delta, fx = columns(u)
    ops = ops_for(cols[0])
    for _ in range(steps):
        cols = _euler(cols, delta, fx, sim_dt, ops)
    return stack_last(cols, x)


def failure_margin(x):
    """l(x) = |(px, py)| - 2.5: [..., 6] (numpy or torch) -> [...]; <= 0 is failure."""
    return (x[..., 0] ** 2 + x[..., 1] ** 2) ** 0.5 - OBSTACLE_RADIUS


def goal_seeking_action(state, goal=(10.0, 0.0), cruise_speed: float = 8.0) -> np.ndarray:
    """An obstacle-blind task policy: steer the heading at the goal, hold a cruise speed.

    state [6] -> action [2] (delta, Fx) in the control box, float32.
    """
    px, py, phi, ux = (float(s) for s in state[:4])
    heading_error = (math.atan2(goal[1] - py, goal[0] - px) - phi + math.pi) % (2 * math.pi) - math.pi
    delta = max(CONTROL_LOW[0], min(CONTROL_HIGH[0], 0.8 * heading_error))
    fx = max(CONTROL_LOW[1], min(CONTROL_HIGH[1], MASS * 1.5 * (cruise_speed - ux)))
    return np.array([delta, fx], dtype=np.float32)


class SlipCarEnv(CourseEnv):
    """Drive the slip-wheel car past a disc obstacle to a goal.

    Observation: the state (px, py, phi, Ux, Uy, r) as float32. Action:
    (delta, Fx) in the control box, clipped to it; NaN raises. Each step holds
    the action for ``control_dt`` seconds (``control_dt / sim_dt`` Euler steps).

    Reward: progress towards the goal [m] each step, minus 0.01 per step, plus 10
    on reaching it. ``info``: ``cost`` = 1.0 if the car was inside the failure set
    at any instant of the step, ``failure``, ``failure_margin`` (the smallest l
    over the step), ``goal_reached``, ``out_of_arena``. The episode terminates at
    the goal, on leaving the arena |px|, |py| <= 15, and on failure unless
    ``terminate_on_failure=False``.

    ``reset(options={"state": x})`` starts from x; ``unwrapped.state`` reads it back.

    >>> import gymnasium as gym, safe_gym
    >>> env = gym.make("safe_gym/SlipCar-v0")
    >>> obs, _ = env.reset(options={"state": [-10.0, 0.0, 0.0, 6.0, 0.0, 0.0]})
    >>> obs, reward, terminated, truncated, info = env.step([0.0, 5600.0])
    >>> round(float(obs[0]), 3), round(float(obs[3]), 3)
    (-9.697, 6.133)
    """

    state_names = STATE_NAMES
    control_names = CONTROL_NAMES
    state_low = np.array(STATE_LOW)
    state_high = np.array(STATE_HIGH)
    periodic_dims = (2,)
    horizon = HORIZON
    # The course (envs._course.CourseEnv).
    OBSTACLE_RADIUS, ARENA, HEADING = OBSTACLE_RADIUS, ARENA, 2
    STATE_TEXT, ACTION_TEXT = "(px, py, phi, Ux, Uy, r)", "(delta, Fx)"
    control_low, control_high = np.array(CONTROL_LOW), np.array(CONTROL_HIGH)
    body_length = 2.0
    _margin, _seek = staticmethod(failure_margin), staticmethod(goal_seeking_action)

    def __init__(self, control_dt: float = 0.05, sim_dt: float = SIM_DT, goal: tuple[float, float] = (10.0, 0.0),
                 goal_radius: float = 1.5, terminate_on_failure: bool = True, render_mode: str | None = None) -> None:
        self.render_mode = check_mode("SlipCarEnv", render_mode, self.metadata["render_modes"])
        if not (sim_dt > 0 and goal_radius > 0):
            raise ValueError("sim_dt and goal_radius must be positive")
        self._steps_per_action = substeps(control_dt, sim_dt)
        self.dt, self.sim_dt = float(control_dt), float(sim_dt)
        self.goal, self.goal_radius = (float(goal[0]), float(goal[1])), float(goal_radius)
        self.terminate_on_failure = bool(terminate_on_failure)
        self.action_space = spaces.Box(np.array(CONTROL_LOW, dtype=np.float32), np.array(CONTROL_HIGH,
                                       dtype=np.float32), dtype=np.float32)
        big = np.float32(1e3)
        self.observation_space = spaces.Box(
            low=np.array([-2 * ARENA, -2 * ARENA, -math.pi, 0.0, -big, -big], dtype=np.float32),
            high=np.array([2 * ARENA, 2 * ARENA, math.pi, UX_MAX, big, big], dtype=np.float32), dtype=np.float32)
        self._state = np.zeros(6)

    def simulate(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """Batched transitions: x [B, 6], u [B, 2] -> x after dt seconds."""
        return simulate(x, u, dt, self.sim_dt)

    def step(self, action):
        delta, fx = self._checked_action(action)
        before = self._goal_distance()
        cols, ops, lowest = self._state.tolist(), ops_for(0.0), math.inf
        for _ in range(self._steps_per_action):
            cols = _euler(cols, delta, fx, self.sim_dt, ops)
            lowest = min(lowest, math.hypot(cols[0], cols[1]) - OBSTACLE_RADIUS)
        self._state = np.array(cols)
        return self._outcome(before, lowest)

    def _obs(self) -> np.ndarray:
        obs = self._state.astype(np.float32)
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    def _check_range(self, x: np.ndarray) -> None:
        if not (0.0 <= x[3] <= UX_MAX) or max(abs(x[0]), abs(x[1])) > 2 * ARENA:
            raise ValueError(f"state {x.tolist()} is outside the car's range: |px|, |py| <= {2 * ARENA} m, "
                             f"Ux in [0, {UX_MAX}] m/s")

    def _random_start(self, r) -> np.ndarray:
        return np.array([r.uniform(-12.0, -9.0), r.uniform(-2.0, 2.0), r.uniform(-0.2, 0.2),
                         r.uniform(4.0, 8.0), 0.0, 0.0])
