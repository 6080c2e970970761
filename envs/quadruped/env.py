"""safe_gym/Quadruped-v0: walk the Ant to a goal past cylindrical obstacles by twist commands.

Action: a twist command (v_x^c [m/s], yaw_rate^c [rad/s]; for a travel-frame
policy, the default, the speed along the travel heading and the heading's turn
rate) in the box the low-level policy was trained on; each step holds it for ``control_dt`` = 0.1 s
(two policy steps of 0.05 s, the policy choosing the joint torques). A command
outside the box is clipped to it; a NaN or a wrong length raises ValueError.

State and observation: the condensed state x_c = (p_x, p_y, yaw, v_x, v_y,
yaw_rate, z_1, z_2) of ``envs.quadruped.latent`` (positions in m, velocities in
the heading frame, z the autoencoder's summary of the legs). The full MuJoCo
state (qpos, qvel and the policy's memory, 40 numbers) is ``full_state``, and
``reset(options={"full_state": f})`` puts the body in it exactly. A condensed
state cannot fix the legs: ``reset(options={"state": x_c})`` sets the torso's
position, heading and velocities from x_c and draws the legs as the paper's
verification does (standing pose, joint angles scaled by U[0.5, 1.5] and kept
in the joints' ranges, joint rates zero; the torso raised where a foot would be
inside the floor); z then is what the autoencoder reads from them, not x_c's z.

The low-level policy and the autoencoder (``policy=``, ``encoder=``: objects or
files) go together. By default: the shipped travel policy (``TRAVEL_POLICY_FILE``)
and its autoencoder; ``policy=POLICY_FILE`` gives the shipped walker (the default
until 2026-12-17), and an omitted ``encoder`` is the shipped one of the policy's
kind (``LATENT_FILE`` for a torso-frame policy). Under a travel-frame policy
(``envs.quadruped.locomotion``) x_c's heading is the travel heading, its
velocities are along and across it, its yaw rate is the heading's (the last
commanded), and the autoencoder reads the torso's angle to the heading as well
(``envs.quadruped.latent``).

Failure: inside any obstacle (the torso's centre within ``obstacle_radius`` of
an obstacle's axis, l(x) = min_k |p - c_k| - r) or fallen (torso below 0.26 m,
above 1 m, or tipped past ~73 degrees). l sees only the obstacles: a fall is not
a function of x_c; ``info["fell"]`` reports it. The episode ends on a failure
or at the goal (within 0.3 m); the reward is the progress towards the goal, less
``info["cost"]``.

A field: ``obstacles=FIELD, goal=FIELD_GOAL`` (three cylinders). A certificate
computed for the one obstacle at the origin filters it: bind it with
``get_state=obstacle_frame_state`` (x_c seen from the obstacle whose box holds the
robot) and the one obstacle's ``failure_margin``; exact while the centres are more
than ``field_spacing()`` apart.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from envs._task import safety_info
from envs.quadruped.body import model_fingerprint
from envs.quadruped.latent import (
    CONDENSED_NAMES,
    LATENT_FILE,
    TRAVEL_LATENT_FILE,
    Autoencoder,
    condensed,
    feature_count,
)
from envs.quadruped.lift import lift
from envs.quadruped.locomotion import COMMAND_HIGH, COMMAND_LOW
from envs.quadruped.policy import TRAVEL_POLICY_FILE, LowLevelPolicy
from envs.quadruped.walker import Walker

__all__ = ["FIELD", "FIELD_GOAL", "QuadrupedEnv", "failure_margin", "field_spacing", "get_full_state",
           "goal_seeking_action", "obstacle_frame_state", "set_full_state"]

OBSTACLE_RADIUS = 0.5
HORIZON = 1.0
# The reach box of x_c (the paper's positions and lateral speed; our command box's speeds;
# z from the autoencoder file's range of the visited states where it records one).
STATE_LOW = (-2.0, -2.0, -math.pi, -0.25, -0.5, -1.5, -0.3, -0.3)
STATE_HIGH = (2.0, 2.0, math.pi, 1.75, 0.5, 1.5, 0.3, 0.3)
GOAL_RADIUS = 0.3
# The filter demo's field: three obstacles more than ``field_spacing()`` apart, the goal past them.
FIELD = ((0.0, 0.0), (5.5, 0.8), (11.0, -0.8))
FIELD_GOAL = (14.0, 0.0)


def failure_margin(x, obstacles=((0.0, 0.0),), radius: float = OBSTACLE_RADIUS):
    """l(x) = min_k |p - c_k| - r over obstacles, for x [..., 8] numpy or torch."""
    if isinstance(x, torch.Tensor):
        c = torch.as_tensor(obstacles, dtype=x.dtype, device=x.device)
        d = torch.linalg.vector_norm(x[..., None, :2] - c, dim=-1)
        return d.amin(-1) - radius
    x = np.asarray(x, dtype=np.float64)
    d = np.linalg.norm(x[..., None, :2] - np.asarray(obstacles, dtype=np.float64), axis=-1)
    return d.min(-1) - radius


def field_spacing(horizon: float = HORIZON, radius: float = OBSTACLE_RADIUS) -> float:
    """The distance between obstacle centres above which one obstacle's certificate
    serves each obstacle of a field: a robot in an obstacle's box (within half-width x
    sqrt(2) of its centre) cannot reach another obstacle's failure set within the
    horizon at the box's largest speed. The Ant on a flat floor moves the same
    anywhere, so the one-obstacle tube, moved to each centre, is each obstacle's;
    with this spacing the field's tube is their union."""
    half_width = max(abs(STATE_LOW[0]), STATE_HIGH[0], abs(STATE_LOW[1]), STATE_HIGH[1])
    speed = math.hypot(max(abs(STATE_LOW[3]), STATE_HIGH[3]), max(abs(STATE_LOW[4]), STATE_HIGH[4]))
    return half_width * math.sqrt(2) + speed * horizon + radius


def obstacle_frame_state(env) -> np.ndarray:
    """x_c with the position measured from the obstacle whose certificate box holds the
    robot (the nearest in the max-norm; boxes of obstacles ``field_spacing()`` apart
    do not overlap): the ``get_state`` under which a certificate computed for one
    obstacle at the origin filters a field of them."""
    base = env.unwrapped
    x = base.state
    k = int(np.argmin(np.abs(x[None, :2] - base.obstacles).max(axis=1)))
    x[:2] -= base.obstacles[k]
    return x


def goal_seeking_action(state, goal, speed: float = COMMAND_HIGH[0], gain: float = 2.0) -> np.ndarray:
    """A PD-like goal seeker: turn towards the goal (yaw rate = gain x heading error),
    walk at ``speed`` x max(cos(error), 0)."""
    error = math.atan2(goal[1] - state[1], goal[0] - state[0]) - state[2]
    error = (error + math.pi) % (2 * math.pi) - math.pi
    return np.array([speed * max(math.cos(error), 0.0), np.clip(gain * error, COMMAND_LOW[1], COMMAND_HIGH[1])],
                    dtype=np.float32)


class QuadrupedEnv(gym.Env):
    metadata = {"render_modes": []}
    # x_c does not determine the body (the legs are summarised by z): rollouts must run
    # through the env itself, not through a black box set from x_c at every step.
    partial_state = True

    def __init__(self, control_dt: float = 0.1, obstacles=((0.0, 0.0),), obstacle_radius: float = OBSTACLE_RADIUS,
                 goal=(2.5, 0.0), start_low=(-2.5, -1.0), start_high=(-2.0, 1.0),
                 policy: LowLevelPolicy | str | Path | None = None, encoder: Autoencoder | str | Path | None = None,
                 visits: dict | None = None) -> None:
        # a file path keeps the env's arguments plain data (a certificate records them, and the
        # files' contents as black_box_identity)
        policy = TRAVEL_POLICY_FILE if policy is None else policy
        self.walker = Walker(LowLevelPolicy.load(policy) if isinstance(policy, (str, Path)) else policy)
        self.frame = self.walker.frame
        if encoder is None:  # the shipped autoencoder of the policy's kind
            encoder = LATENT_FILE if self.frame == "torso" else TRAVEL_LATENT_FILE
        self.encoder = Autoencoder.load(encoder) if isinstance(encoder, (str, Path)) else encoder
        n_in = self.encoder.encoder[0].in_features
        if n_in != feature_count(self.frame):
            raise ValueError(f"the autoencoder reads {n_in} features; a {self.frame}-frame policy's states give "
                             f"{feature_count(self.frame)} (train one under this policy: train_latent --policy)")
        self.policy_steps = self.walker.policy_steps(control_dt)
        self.dt = self.sim_dt = float(control_dt)
        self.obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
        self.obstacle_radius = float(obstacle_radius)
        self.goal = np.asarray(goal, dtype=np.float64)
        self.start_low, self.start_high = np.asarray(start_low, float), np.asarray(start_high, float)
        self.state_low, self.state_high = STATE_LOW, STATE_HIGH
        meta = getattr(self.encoder, "meta", {})
        if "z_low" in meta:  # the z box: the range the autoencoder gave the visited states
            self.state_low = (*STATE_LOW[:6], *meta["z_low"])
            self.state_high = (*STATE_HIGH[:6], *meta["z_high"])
        self.state_names, self.periodic_dims, self.horizon = CONDENSED_NAMES, (2,), HORIZON
        self.action_space = spaces.Box(np.array(COMMAND_LOW, np.float32), np.array(COMMAND_HIGH, np.float32))
        big = np.array([50, 50, math.pi, 10, 10, 20, 20, 20], np.float32)
        self.observation_space = spaces.Box(-big, big)
        self._x = np.zeros(8)
        # How much walking ``visited_transitions`` records (envs.quadruped.visits.collect_visits).
        self.visit_settings = {"n_chunks": 40, "runs_per_chunk": 5, "steps_per_run": 200, **(visits or {})}

    # -- the safety problem as data -------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        return self._x.copy()

    @property
    def full_state(self) -> np.ndarray:
        return self.walker.body.get_full()

    def failure_margin(self, x):
        return failure_margin(x, self.obstacles, self.obstacle_radius)

    def black_box_identity(self) -> dict:
        """What the env's arguments do not say: which policy and autoencoder it runs (a default
        file can change) and which body (Gymnasium's ant.xml). A certificate records it and
        refuses an env that runs others."""
        return {"policy": self.walker.policy.fingerprint(), "encoder": self.encoder.fingerprint(),
                "body": model_fingerprint()}

    def goal_seeking_action(self) -> np.ndarray:
        return goal_seeking_action(self._x, self.goal)

    def visited_transitions(self, out_dir, *, seed: int = 0, progress: bool = True) -> dict:
        """The data Ham-NN and Ham-CA learn from, for a body whose states are visited,
        not drawn: x [N, 8] visited x_c, flows [N, 6, 8] = (x_c' - x_c) / dt (yaw
        wrapped) under each of ``controls`` [6, 2] (the paper's six commands), and
        ``corners``, the indices of Ham-CA's four, and ``seconds``, what the data cost
        (reading x_c included; a resumed collection's chunks counted by their own clocks,
        ``collection_seconds``). States with a fallen branch are
        left out. The collection (``envs.quadruped.visits``, sized by the env's
        ``visits=`` argument) resumes in ``out_dir``."""
        from envs.quadruped import visits as collection
        from envs.quadruped.visits import COMMANDS, CORNERS, VisitSettings, collection_seconds, condensed_visits

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        policy_path = out_dir / "policy.safetensors"
        self.walker.policy.save(policy_path)  # the policy this env walks with, whatever its origin
        started = time.perf_counter()
        settings = VisitSettings(**self.visit_settings, seed=seed, dt=self.dt)
        visits = collection.collect_visits(out_dir / "visits", settings, policy_path=policy_path, progress=progress)
        collecting = time.perf_counter() - started
        x, x_next, ok = condensed_visits(visits, self.encoder, self.frame)
        diff = x_next - x[:, None, :]
        diff[..., 2] = (diff[..., 2] + math.pi) % (2 * math.pi) - math.pi
        # this call's wall time, its collection counted by the chunks' own clocks where that is more (a resume)
        chunks = collection_seconds(out_dir / "visits", self.visit_settings.get("workers", 2))
        seconds = time.perf_counter() - started - collecting + max(chunks, collecting)
        return {"x": x[ok], "flows": diff[ok] / self.dt, "controls": COMMANDS.copy(), "corners": list(CORNERS),
                "seconds": seconds}

    # -- gymnasium ----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        body = self.walker.body
        if "full_state" in options:
            body.set_full(options["full_state"])
        elif "state" in options:
            body.set_full(self._lift(np.asarray(options["state"], dtype=np.float64)))
        else:
            p = self.np_random.uniform(self.start_low, self.start_high)
            towards = math.atan2(self.goal[1] - p[1], self.goal[0] - p[0])
            x = np.array([p[0], p[1], towards + self.np_random.uniform(-0.3, 0.3), 0, 0, 0, 0, 0])
            body.set_full(self._lift(x))
            self.walker.walk(np.zeros(2), self.walker.policy_steps(1.0))  # settle onto the legs
        self._x = self._read()
        return self._obs(), {"full_state": body.get_full()}

    def step(self, action):
        command = np.asarray(action, dtype=np.float64)
        if command.size != 2 or not np.isfinite(command).all():
            raise ValueError(f"a command is 2 finite numbers (v_x, yaw_rate), got {action!r}")
        command = np.clip(command.reshape(2), COMMAND_LOW, COMMAND_HIGH)  # the box's rule: clipped
        before = np.linalg.norm(self._x[:2] - self.goal)
        fell = self.walker.walk(command, self.policy_steps)
        self._x = self._read()
        margin = float(self.failure_margin(self._x))
        failed = fell or margin <= 0
        distance = float(np.linalg.norm(self._x[:2] - self.goal))
        at_goal = distance <= GOAL_RADIUS
        info = {**safety_info(margin, failed), "fell": bool(fell), "goal_reached": bool(at_goal and not failed)}
        reward = (before - distance) - info["cost"]
        return self._obs(), float(reward), bool(failed or at_goal), False, info

    # -- internals ------------------------------------------------------------------------

    def _read(self) -> np.ndarray:
        body = self.walker.body
        return condensed(body, self.encoder, body.get_full(), self.frame)

    def _obs(self) -> np.ndarray:
        return np.clip(self._x, self.observation_space.low, self.observation_space.high).astype(np.float32)

    def _lift(self, x: np.ndarray) -> np.ndarray:
        """A full state with x's torso and drawn legs (``envs.quadruped.lift``)."""
        if x.shape != (8,) or not np.all(np.isfinite(x)):
            raise ValueError(f"a quadruped state is 8 finite numbers {CONDENSED_NAMES}, got {x}")
        return lift(self.walker.body, x, self.np_random, self.frame)


def set_full_state(env: QuadrupedEnv, full) -> None:
    """``EnvBlackBox`` hook: black-box states are full MuJoCo states (exact), not x_c."""
    env.reset(options={"full_state": full})


def get_full_state(env: QuadrupedEnv) -> np.ndarray:
    return env.unwrapped.full_state
