"""The env the low-level policy is trained in: track a twist command.

Observation: the body's proprioception (``Body.proprioception``) and the command
(v_x^c, yaw_rate^c). Action: the 8 joint torques in [-1, 1], held for one policy
step (5 x 0.01 s). A new command is drawn every ``command_period`` seconds,
uniform in the command box (and with probability 0.1 exactly zero: standing
still is a command too). The episode ends when the body falls (torso below
0.26 m or above 1 m, or tipped past ~73 degrees) and is truncated after
``max_steps`` policy steps.

Reward per step: 2 for staying up, less the tracking errors |v_x - v_x^c| +
0.5 |v_y| + YAW_WEIGHT |r - r^c| and small penalties on the vertical and tilting
velocities, the torques and their changes; falling costs 10. The errors enter as
absolute values, not through the exp(-e^2 / sigma^2) kernels of legged-locomotion
work: from a standing start a kernel is flat (a first trial with it stood still
for 450k steps, earning the yaw term), an absolute error pulls towards the command
from anywhere. The bonus for staying up must outweigh what a flailing body pays
per step, or the policy learns to fall early (a second trial, with 1, did). With
YAW_WEIGHT 0.5 the shipped policy (1.68M steps) walks forward on command but has
not learned to turn; continuing with 1.5 lost the forward tracking within 1.3M
more steps (an experiment, not shipped).

Three options (``train_policy --yaw-weight --commands --mirror``) aim at turning:
``yaw_weight`` replaces YAW_WEIGHT; ``commands="turns"`` draws turning in place
and straight walking as commands of their own (``draw_command``); ``mirror``
shows the network the mirror image of the world whenever r^c < 0 and mirrors
its action back (``envs.quadruped.mirror``), so it learns one turning direction
from the experience of both. With turn-only commands (no mirror) PPO learned to
turn one way within 0.9M steps and not the other, which is why the mirror exists.

``frame="travel"`` changes what the command means: the yaw rate turns a travel
heading psi (psi' = r^c, kept by the env, drawn at reset within
``travel_spread`` of the torso's yaw) and v_x^c is the speed along it; the torso may face anywhere. The
reward's errors are then |v_par - v^c| + |v_perp| of the torso's world velocity
in psi's frame, less TORSO_RATE_WEIGHT |torso yaw rate| (the torso should not
spin; nothing pulls it to face psi). The observation's command part is
``travel_features``: v^c (cos, sin) of psi seen from the torso, (cos, sin) of
that angle alone (the direction matters at v^c = 0 too) and r^c. Why: the Ant's
four legs sit symmetrically round its torso, so it can walk any way without
turning; a heading that the policy keeps turns exactly at the commanded rate,
and the body only has to bend its path after it, which is the lateral
acceleration a robot that turns must make too. Every PPO run that tracked the
torso's own yaw rate walked without turning or turned without walking. Nine travel
runs (up to 3.9M steps, from scratch or warm-started from the walker,
``across_weight`` 1 or 0) ended without tracking (CHANGELOG.md, the quadruped as it was built): with the
heading anywhere round the torso, walking straight ahead costs more than standing
on average (v^c (1 + 2/pi) against v^c), so PPO unlearnt the walker's gait.

``quarter_turns`` (travel frame only) shows the network the body with its legs
relabelled by quarter turns (``envs.quadruped.quarter_turn``) so that the heading
is within 45 degrees of its torso axis; the env maps its torques back. There,
walking straight ahead costs v^c (1 - cos a + |sin a|), 0.47 v^c on average, and
the walker's gait is worth keeping (``train_policy --init-walker``).

``drawn_starts`` p: a share p of the episodes starts from a state drawn as the
verification draws it (``envs.quadruped.lift``: x_c uniform in ``drawn_box``,
the legs at random, the joints still, the torso already moving), not from the
standing reset, so that the policy learns to recover from the states its
certificate is verified from (within the 1 s horizon, under random commands, the
shipped travel policy's first stage fell from 14 of 600 of them; its second stage,
fine-tuned with p = 0.3, from 5 of 2,000, and from 13 of 10,000 in
``bench/quadruped_falls.py``).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.quadruped import mirror as mirroring
from envs.quadruped import quarter_turn
from envs.quadruped.body import ACTION_DIM, PROPRIO_DIM, Body
from envs.quadruped.lift import lift

__all__ = ["COMMAND_HIGH", "COMMAND_LOW", "FRAMES", "LocomotionEnv", "draw_command", "tracking_reward",
           "along_across", "travel_features", "travel_reward", "wrap"]

# The command box the policy is trained on: forward speed [m/s], yaw rate [rad/s].
COMMAND_LOW = (0.0, -1.0)
COMMAND_HIGH = (1.5, 1.0)
FALL_PENALTY = 10.0
ALIVE = 2.0
YAW_WEIGHT = 0.5
# "turns": the shares of each kind of command drawn (see draw_command).
TURN_MIX = dict(zero=0.1, turn=0.35, straight=0.2)
COMMAND_MIXES = ("uniform", "turns", "in_place")
FRAMES = ("torso", "travel")
TORSO_RATE_WEIGHT = 0.1


def draw_command(rng: np.random.Generator, low, high, commands: str = "uniform") -> np.ndarray:
    """A training command. "uniform": 10 % zero, the rest uniform in the box.
    "turns": 10 % zero, 35 % turning in place (v^c = 0, |r^c| uniform in
    [0.3, r_max]), 20 % straight (r^c = 0), the rest uniform in the box; turning in
    place is the skill PPO finds last, so it gets a share of its own. "in_place":
    10 % zero, the rest turning in place (the turning expert of ``distill``)."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    u = rng.random()
    zero, turn, straight = TURN_MIX["zero"], TURN_MIX["turn"], TURN_MIX["straight"]
    if u < zero:
        return np.zeros(2)
    if commands == "in_place" or (commands == "turns" and u < zero + turn):
        side = high[1] if rng.random() < 0.5 else low[1]
        return np.array([0.0, np.sign(side) * rng.uniform(0.3, abs(side))])
    if commands == "turns" and u < zero + turn + straight:
        return np.array([rng.uniform(low[0], high[0]), 0.0])
    return rng.uniform(low, high)


def _check_options(low, high, command_period, yaw_weight, commands, frame="torso", mirror=False) -> None:
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if frame == "travel" and (mirror or commands != "uniform"):
        raise ValueError("frame='travel' turns its heading exactly: it takes commands='uniform' and no mirror")
    if low.shape != (2,) or high.shape != (2,) or not np.all(np.isfinite(low) & np.isfinite(high) & (low <= high)):
        raise ValueError(f"the command box is two finite pairs with low <= high, got {low}, {high}")
    if not (math.isfinite(command_period) and command_period > 0):
        raise ValueError(f"command_period must be a positive number of seconds, got {command_period}")
    if not (math.isfinite(yaw_weight) and yaw_weight >= 0):
        raise ValueError(f"yaw_weight must be finite and >= 0, got {yaw_weight}")
    if commands not in COMMAND_MIXES:
        raise ValueError(f"commands must be one of {COMMAND_MIXES}, got {commands!r}")
    if commands != "uniform" and not (low[1] <= -0.3 and high[1] >= 0.3):
        raise ValueError(f"commands={commands!r} turns in place at 0.3 rad/s and more both ways: "
                         f"the box's yaw rates must reach -0.3 and 0.3, got [{low[1]}, {high[1]}]")


def _check_drawn(drawn_starts, drawn_box) -> tuple:
    if not (math.isfinite(drawn_starts) and 0 <= drawn_starts <= 1):
        raise ValueError(f"drawn_starts is a probability in [0, 1], got {drawn_starts}")
    if not drawn_starts:
        return 0.0, None
    box = None if drawn_box is None else np.asarray(drawn_box, dtype=np.float64)
    if box is None or box.shape != (2, 8) or not np.all(np.isfinite(box) & (box[0] <= box[1])):
        raise ValueError("drawn_starts needs drawn_box: x_c's box as (low, high), 8 finite numbers each, "
                         f"low <= high (envs.quadruped.env.STATE_LOW, STATE_HIGH), got {drawn_box}")
    return float(drawn_starts), box


def _reward(error: float, vertical: float, tilt_rate: float, action, last_action) -> float:
    """The stay-up bonus less the tracking error and the small penalties both frames share."""
    return float(ALIVE - error - 0.1 * vertical ** 2 - 0.01 * tilt_rate - 0.005 * np.sum(np.square(action))
                 - 0.005 * np.sum(np.square(np.subtract(action, last_action))))


def tracking_reward(twist, command, vertical: float, tilt_rate: float, action, last_action,
                    yaw_weight: float = YAW_WEIGHT) -> float:
    vx, vy, yaw_rate = twist
    error = abs(vx - command[0]) + 0.5 * abs(vy) + yaw_weight * abs(yaw_rate - command[1])
    return _reward(error, vertical, tilt_rate, action, last_action)


def travel_features(command, travel: float, yaw: float) -> np.ndarray:
    """The command as a travel-frame policy sees it: [v cos a, v sin a, cos a, sin a, r] with
    a = travel - yaw, the travel heading seen from the torso."""
    a = travel - yaw
    c, s = math.cos(a), math.sin(a)
    return np.array([command[0] * c, command[0] * s, c, s, command[1]])


def along_across(velocity_xy, travel: float) -> tuple[float, float]:
    """A world-frame ground velocity's components along and across the heading ``travel``."""
    c, s = math.cos(travel), math.sin(travel)
    return c * velocity_xy[0] + s * velocity_xy[1], -s * velocity_xy[0] + c * velocity_xy[1]


def travel_reward(velocity_xy, travel: float, command, vertical: float, tilt_rate: float, torso_rate: float,
                  action, last_action, across_weight: float = 1.0) -> float:
    """The travel frame's reward: the world velocity's errors along and across the heading.
    With ``across_weight`` w < 1 a walk phi off the heading at the commanded speed costs
    v^c (1 - cos phi + w |sin phi|): at w = 0 a walk in a random direction costs what
    standing does (v^c on average), so standing is no longer the safe bet."""
    along, across = along_across(velocity_xy, travel)
    error = abs(along - command[0]) + across_weight * abs(across) + TORSO_RATE_WEIGHT * abs(torso_rate)
    return _reward(error, vertical, tilt_rate, action, last_action)


class LocomotionEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, command_low=COMMAND_LOW, command_high=COMMAND_HIGH, command_period: float = 3.0,
                 max_steps: int = 400, frame_skip: int = 5, yaw_weight: float = YAW_WEIGHT,
                 commands: str = "uniform", mirror: bool = False, frame: str = "torso",
                 travel_spread: float = math.pi, across_weight: float = 1.0, quarter_turns: bool = False,
                 drawn_starts: float = 0.0, drawn_box=None) -> None:
        self.command_low = np.asarray(command_low, dtype=np.float64)
        self.command_high = np.asarray(command_high, dtype=np.float64)
        _check_options(self.command_low, self.command_high, command_period, yaw_weight, commands, frame, mirror)
        if not (math.isfinite(travel_spread) and 0 <= travel_spread <= math.pi):
            raise ValueError(f"travel_spread must be in [0, pi], got {travel_spread}")
        if not (math.isfinite(across_weight) and across_weight >= 0):
            raise ValueError(f"across_weight must be finite and >= 0, got {across_weight}")
        self.frame, self.travel, self.travel_spread = frame, 0.0, float(travel_spread)
        self.across_weight = float(across_weight)
        if quarter_turns and frame != "travel":
            raise ValueError("quarter_turns relabels the legs by the travel heading: it needs frame='travel'")
        self.quarter_turns, self._quarters = bool(quarter_turns), 0
        self.drawn_starts, self.drawn_box = _check_drawn(drawn_starts, drawn_box)
        self.body = Body(frame_skip)
        self.yaw_weight, self.commands, self.mirror = float(yaw_weight), commands, bool(mirror)
        self.command_steps = max(1, round(command_period / self.body.policy_dt))
        self.max_steps = int(max_steps)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        n_command = 5 if frame == "travel" else 2
        self.observation_space = spaces.Box(-np.inf, np.inf, (PROPRIO_DIM + n_command,), np.float32)
        self.command = np.zeros(2)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._steps = 0
        if self.drawn_starts and self.np_random.random() < self.drawn_starts:
            x = self.np_random.uniform(*self.drawn_box)
            x[:2] = 0.0
            lift(self.body, x, self.np_random, self.frame)  # the verification's draw (travel: heading x[2])
            self._draw_command()
            self.travel = x[2]
            return self._obs(), {"command": self.command.copy()}
        self.body.stand(self.np_random)
        self._draw_command()
        if self.frame == "travel":  # drawn last: the torso frame's stream of numbers is unchanged
            self.travel = self.body.yaw() + self.np_random.uniform(-self.travel_spread, self.travel_spread)
        return self._obs(), {"command": self.command.copy()}

    def step(self, action):
        previous = self.body.last_action.copy()
        if self._mirrored():
            action = mirroring.action(np.clip(action, -1.0, 1.0))
        if self.quarter_turns:
            action = quarter_turn.action_back(np.clip(action, -1.0, 1.0), self._quarters)
        self.body.apply(action)
        self._steps += 1
        fallen = self.body.fallen()
        rot = self.body.rotation()
        angular_world = rot @ self.body.data.qvel[3:6]
        tilt_rate = float(angular_world[0] ** 2 + angular_world[1] ** 2)
        if self.frame == "travel":
            self.travel = wrap(self.travel + self.command[1] * self.body.policy_dt)
            reward = travel_reward(self.body.data.qvel[:2], self.travel, self.command, self.body.data.qvel[2],
                                   tilt_rate, float(angular_world[2]), self.body.last_action, previous,
                                   self.across_weight)
        else:
            reward = tracking_reward(self.body.twist(), self.command, self.body.data.qvel[2], tilt_rate,
                                     self.body.last_action, previous, self.yaw_weight)
        if fallen:
            reward -= FALL_PENALTY
        if self._steps % self.command_steps == 0:
            self._draw_command()
        info = {"command": self.command.copy(), "twist": np.array(self.body.twist())}
        if self.frame == "travel":
            info["travel"] = self.travel
            info["along_across"] = np.array(along_across(self.body.data.qvel[:2], self.travel))
        return self._obs(), reward, fallen, self._steps >= self.max_steps, info

    def _draw_command(self) -> None:
        self.command = draw_command(self.np_random, self.command_low, self.command_high, self.commands)
        self.body.last_command = self.command.copy()

    def _mirrored(self) -> bool:
        return self.mirror and self.command[1] < 0

    def _obs(self) -> np.ndarray:
        if self.frame == "travel":
            features = travel_features(self.command, self.travel, self.body.yaw())
            obs = np.concatenate([self.body.proprioception(), features])
            if self.quarter_turns:  # the network sees the heading within 45 degrees of its torso axis
                self._quarters = int(quarter_turn.quarters(obs))
                obs = quarter_turn.turned(obs, self._quarters)
            return obs.astype(np.float32)
        obs = np.concatenate([self.body.proprioception(), self.command])
        return (mirroring.observation(obs) if self._mirrored() else obs).astype(np.float32)


def wrap(angle: float) -> float:
    """An angle in [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi
