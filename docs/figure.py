"""The README's picture: the quickstart's certificate, a BRT slice, the obstacle-blind goal
seeker from one start without the filter and with it.

    python docs/figure.py        # writes docs/img/brt_slice.png (about a minute)
"""

from pathlib import Path

import gymnasium as gym

import safe_gym
from safe_gym.evaluate import as_policy
from safe_gym.plots import brt_slice, rollout

if __name__ == "__main__":
    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.compute_certificate(env, progress=False)  # the quickstart's certificate
    start, goal = [-4.5, 1.0, 2.0, 0.0, 0.0], as_policy("goal", env)  # a start with room to get round
    paths = [(*rollout(env, goal, start), "goal seeker, unfiltered"),
             (*rollout(safe_gym.SafetyFilterWrapper(env, cert), goal, start), "goal seeker, filtered")]
    out = Path(__file__).parent / "img" / "brt_slice.png"
    brt_slice(cert, start, trajectories=paths, path=out, title="Bicycle: the BRT at v = 2 m/s, heading 0, steering 0")
    print(out)
