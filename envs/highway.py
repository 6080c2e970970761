"""highway-env's parking lot, a simulator nobody here wrote: the ego car's state, its failure
margin and its own vehicle dynamics as functions, for ``safe_gym.adapt``.

The env is highway-env's ``parking-v0`` unchanged, with a fixed layout (``FixedLayout``):
parked cars in ``PARKED`` spots, so that the failure set a certificate is computed for is the
one every episode meets (highway-env draws its parked cars anew each episode). The ego car
starts at the lot's centre with a random heading at rest; the goal is a free spot.

State x = (x, y, heading, speed) of the ego vehicle [m, m, rad, m/s]; control u = highway-env's
continuous action (acceleration, steering) in [-1, 1]^2, which it maps to [-5, 5] m/s^2 and
[-pi/4, pi/4] rad. Its kinematics (``highway_env.vehicle.kinematics.Vehicle.step``, a bicycle
with slip angle beta = arctan(tan(steering) / 2)) are not control-affine in the steering.

Failure: the ego car touching a wall or a parked car. l(x) is the smallest signed distance
between the three discs that cover the ego's 5 m x 2 m body and the obstacles' rectangles,
less the distance it covers in one simulation frame (highway-env flags a crash when the
bodies would meet within the frame): l > 0 means highway-env reports no crash.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

__all__ = ["FRAME", "PARKED", "STATE_HIGH", "STATE_LOW", "FixedLayout", "VehicleProbe", "ego_state",
           "failure_margin", "obstacles", "set_ego_state"]

# Parked cars: (row, spot) of highway-env's 2 x 14 spots ("a"-"b" the upper row, "b"-"c" the lower).
PARKED = (("a", "b", 3), ("a", "b", 6), ("a", "b", 9), ("b", "c", 4), ("b", "c", 7), ("b", "c", 10))
SPOTS, SPOT_WIDTH, SPOT_OFFSET, SPOT_LENGTH = 14, 4.0, 10.0, 8.0  # ParkingEnv._create_road's layout
WALLS = ((0.0, -21.0, 70.0, 1.0), (0.0, 21.0, 70.0, 1.0), (-35.0, 0.0, 1.0, 42.0), (35.0, 0.0, 1.0, 42.0))
CAR_LENGTH, CAR_WIDTH = 5.0, 2.0  # highway_env.vehicle.kinematics.Vehicle
FRAME = 1.0 / 15.0  # parking-v0's simulation step [s]; a policy step is 3 of them
STATE_LOW = (-35.0, -21.0, -math.pi, -5.0)
STATE_HIGH = (35.0, 21.0, math.pi, 5.0)


def obstacles() -> np.ndarray:
    """The failure set's rectangles [R, 5]: centre x, y, length along x, width along y, heading 0."""
    rects = [(x, y, length, width) for x, y, length, width in WALLS]
    for row, _, k in PARKED:
        x = (k + 1 - SPOTS // 2) * SPOT_WIDTH - SPOT_WIDTH / 2
        y = SPOT_OFFSET + 4.0 if row == "a" else -SPOT_OFFSET - 4.0  # parked 4 m into the spot
        rects.append((x, y, CAR_WIDTH, CAR_LENGTH))  # parked along the spot (heading +-pi/2)
    return np.array(rects, dtype=np.float64)


_RECTS = obstacles()
_DISC_OFFSETS = np.array([-1.0, 0.0, 1.0]) * CAR_LENGTH / 3
_DISC_RADIUS = math.hypot(CAR_LENGTH / 6, CAR_WIDTH / 2)


def failure_margin(x) -> np.ndarray:
    """l(x) for states [B, 4] (numpy): the ego's clearance to walls and parked cars [m], less one
    frame's travel; <= 0 is a crash."""
    x = np.asarray(x, dtype=np.float64)
    heading = x[:, 2:3]
    cx = x[:, 0:1] + _DISC_OFFSETS * np.cos(heading)  # [B, 3] disc centres
    cy = x[:, 1:2] + _DISC_OFFSETS * np.sin(heading)
    qx = np.abs(cx[..., None] - _RECTS[:, 0]) - _RECTS[:, 2] / 2  # [B, 3, R]
    qy = np.abs(cy[..., None] - _RECTS[:, 1]) - _RECTS[:, 3] / 2
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    signed = outside + np.minimum(np.maximum(qx, qy), 0.0)
    return signed.min(axis=(1, 2)) - _DISC_RADIUS - np.abs(x[:, 3]) * FRAME


def ego_state(env) -> np.ndarray:
    """(x, y, heading wrapped to [-pi, pi), speed) of the unwrapped parking env's ego car."""
    v = env.vehicle
    heading = (float(v.heading) + math.pi) % (2 * math.pi) - math.pi
    return np.array([v.position[0], v.position[1], heading, v.speed], dtype=np.float64)


def set_ego_state(env, x) -> dict:
    """Put the ego car of the unwrapped parking env in state x (not crashed); its observation."""
    v = env.vehicle
    v.position = np.array(x[:2], dtype=np.float64)
    v.heading, v.speed = float(x[2]), float(x[3])
    v.crashed, v.impact = False, None
    v.on_state_update()
    return env.observation_type.observe()


class VehicleProbe:
    """highway-env's own ``Vehicle`` off the road, stepped from given states: the black box.

    The action is mapped by the env's own action type (its ranges and clipping); each period
    of ``dt`` seconds is that many frames of ``Vehicle.step``, as ``env.step`` runs them. No
    road: no lane lookup and no collisions, which the failure margin accounts for.
    """

    def __init__(self, env) -> None:
        from highway_env.vehicle.kinematics import Vehicle

        self.action_type = env.action_type
        self.vehicle = Vehicle(None, [0.0, 0.0], 0.0, 0.0)

    def simulate(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """States [B, 4] dt seconds later under controls [B, 2] (numpy)."""
        frames = round(dt / FRAME)
        if frames < 1 or abs(frames * FRAME - dt) > 1e-9:
            raise ValueError(f"dt must be a whole number of {FRAME:.4g} s frames, got {dt}")
        v, out = self.vehicle, np.empty((len(x), 4))
        for i, (state, control) in enumerate(zip(np.asarray(x, dtype=np.float64), np.asarray(u))):
            v.position = state[:2].copy()
            v.heading, v.speed = float(state[2]), float(state[3])
            v.action = self._action(control)
            for _ in range(frames):
                v.step(FRAME)
            out[i] = v.position[0], v.position[1], (v.heading + math.pi) % (2 * math.pi) - math.pi, v.speed
        return out

    def _action(self, control) -> dict:
        a, s = (float(c) for c in np.clip(control, -1.0, 1.0))
        low_a, high_a = self.action_type.acceleration_range
        low_s, high_s = self.action_type.steering_range
        return {"acceleration": low_a + (a + 1) * (high_a - low_a) / 2,
                "steering": low_s + (s + 1) * (high_s - low_s) / 2}


class FixedLayout(gym.Wrapper):
    """parking-v0 with its parked cars in ``PARKED`` every episode and the goal in a free spot.

    The parked cars are highway-env ``Obstacle`` objects of a car's size where parking-v0 puts
    ``Vehicle`` objects at rest: the same bodies to crash into, not stepped every frame.

    Give it ``gym.make("parking-v0", config={"vehicles_count": 0})``: the parked cars are this
    wrapper's. ``info["crashed"]`` is highway-env's; ``info["failure"]`` says the same.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if env.unwrapped.config.get("vehicles_count", 0):
            raise ValueError("FixedLayout places the parked cars: make parking-v0 with config={'vehicles_count': 0}")

    def reset(self, **kwargs):
        _, info = self.env.reset(**kwargs)
        from highway_env.vehicle.objects import Landmark, Obstacle

        base = self.env.unwrapped
        road, ego = base.road, base.vehicle
        for lane_index in PARKED:  # static obstacles of a car's size: not stepped, not checked against each other
            lane = road.network.get_lane(lane_index)
            car = Obstacle(road, lane.position(4.0, 0), heading=lane.heading)
            car.LENGTH, car.WIDTH = CAR_LENGTH, CAR_WIDTH
            car.diagonal = math.hypot(CAR_LENGTH, CAR_WIDTH)
            road.objects.append(car)
        goal_lane = road.network.get_closest_lane_index(ego.goal.position, ego.goal.heading)
        if goal_lane in PARKED:  # highway-env drew it among the spots it left free: draw again
            free = [k for k in road.network.lanes_dict() if k not in PARKED and k != ego.lane_index]
            lane = road.network.get_lane(free[base.np_random.integers(len(free))])
            road.objects.remove(ego.goal)
            ego.goal = Landmark(road, lane.position(lane.length / 2, 0), heading=lane.heading)
            road.objects.append(ego.goal)
        return base.observation_type.observe(), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info, failure=bool(info.get("crashed", False)))
        return obs, reward, terminated, truncated, info
