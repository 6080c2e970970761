"""A top-down picture of an obstacle course, drawn in numpy (no display, no extra package):
what ``render()`` returns in ``render_mode="rgb_array"`` (Gymnasium's convention, so that
``RecordVideo`` and SB3's ``VecVideoRecorder`` work)."""

from __future__ import annotations

import math

import numpy as np

SIZE = 256  # pixels a side
GROUND, OBSTACLE, GOAL, CAR, NOSE = (236, 236, 230), (200, 60, 50), (70, 170, 90), (40, 80, 190), (250, 250, 250)


def course(arena: float, obstacle_radius: float, goal, goal_radius: float, x: float, y: float, heading: float,
           car_length: float) -> np.ndarray:
    """[SIZE, SIZE, 3] uint8: the square |px|, |py| <= arena seen from above (north up), the
    disc obstacle at the origin, the goal, and the car as a disc with its heading marked."""
    scale = SIZE / (2 * arena)
    centres = (np.arange(SIZE) + 0.5) / scale - arena
    px, py = np.meshgrid(centres, centres[::-1])  # row 0 is the north edge
    image = np.empty((SIZE, SIZE, 3), dtype=np.uint8)
    image[:] = GROUND
    image[np.hypot(px, py) <= obstacle_radius] = OBSTACLE
    image[np.hypot(px - goal[0], py - goal[1]) <= goal_radius] = GOAL
    body = max(car_length / 2, 1.5 / scale)  # at least a few pixels wide
    image[np.hypot(px - x, py - y) <= body] = CAR
    nose = (x + 0.6 * body * math.cos(heading), y + 0.6 * body * math.sin(heading))
    image[np.hypot(px - nose[0], py - nose[1]) <= 0.35 * body] = NOSE
    return image


def check_mode(env_name: str, render_mode: str | None, modes: list[str]) -> str | None:
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"{env_name} renders {modes}, got render_mode={render_mode!r}")
    return render_mode
