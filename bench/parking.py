"""highway-env's parking lot (``safe_gym/Parking-v0``, through ``safe_gym.adapt``): the black
box's speed, a certificate on the defaults, and a random agent filtered and unfiltered.

1. Black-box queries/s on one core: ``simulate`` of 10,000 random (state, control) pairs, one
   highway-env ``Vehicle`` put in each state and stepped with its own kinematics (no reset).
2. ``compute_certificate(env, grid_shape=GRID)`` on its defaults (Ham-CA; verified with 30,000
   rollouts because the adapted env offers a batched simulate). Kept in
   bench/.work/parking/ and reused by a later run with the same grid.
3. A random agent, 200 episodes from the env's own starts (the ego car at rest at the lot's
   centre, a random heading; six parked cars and the walls), 20 s each: crashes (highway-env's
   ``crashed``) unfiltered and through ``SafetyFilterWrapper(env, cert)`` on its defaults.

    python bench/parking.py                  # about 15 minutes here
    python bench/parking.py --quick          # a smoke run (coarse grid, 5 episodes)
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from _report import BENCH, command, machine, write

import safe_gym
from safe_gym.evaluate import run_episodes

GRID = (51, 31, 24, 11)
WORK = BENCH / ".work" / "parking"


def throughput(env, pairs: int = 10_000) -> dict:
    base = env.unwrapped
    rng = np.random.default_rng(0)
    x = rng.uniform(base.state_low, base.state_high, (pairs, 4))
    u = rng.uniform(-1, 1, (pairs, 2)).astype(np.float32)
    out = {}
    for name, dt in (("frame", base.sim_dt), ("policy_step", base.dt)):
        best = np.inf
        for _ in range(3):
            start = time.perf_counter()
            base.simulate(x, u, dt)
            best = min(best, time.perf_counter() - start)
        out[name] = {"dt": dt, "queries_per_s": pairs / best}
    return out


def certificate(env, grid, quick):
    path = WORK / f"parking_{'x'.join(map(str, grid))}.cert"
    if path.exists() and not quick:
        return safe_gym.Certificate.load(path, env), None
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, grid_shape=grid, progress=False)
    seconds = time.perf_counter() - start
    if not quick:
        WORK.mkdir(parents=True, exist_ok=True)
        cert.save(path)
    return cert, seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    grid, episodes = ((21, 13, 12, 5), 5) if args.quick else (GRID, args.episodes)
    env = gym.make("safe_gym/Parking-v0")
    result = {"machine": machine(), "command": command(), "grid": list(grid), "throughput": throughput(env)}
    print(result["throughput"], flush=True)
    cert, seconds = certificate(env, grid, args.quick)
    result.update(threshold=cert.threshold, epsilon=cert.epsilon, certify_seconds=seconds,
                  certified=cert.provenance.get("created"))
    rows = []
    filtered = ("random, filtered (defaults: the env's preset, a 3-period look-ahead)",
                safe_gym.SafetyFilterWrapper(env, cert))
    for label, run_env in (("random, unfiltered", env), filtered):
        start = time.perf_counter()
        row = run_episodes(run_env, "random", episodes, 0, label, max_steps=100).__dict__
        rows.append(dict(row, seconds=time.perf_counter() - start))
        print(rows[-1], flush=True)
    result["rows"] = rows
    text = markdown(result)
    print(text)
    if not args.quick:
        write("parking", result, text)


def markdown(r) -> str:
    t, m = r["throughput"], r["machine"]
    made = f", {r['certify_seconds']:.0f} s to certify" if r["certify_seconds"] is not None else \
        f" (kept in bench/.work/parking/ from {r['certified']})"
    lines = ["## highway-env's parking lot through the adapter", "",
             f"`{r['command']}` on {m['cpu']}, {m['cores']} cores, torch {m['torch']}, {m['date']}. "
             "`safe_gym/Parking-v0`: highway-env's parking-v0 with six parked cars and its walls, the ego car's "
             "(x, y, heading, speed) through `safe_gym.adapt`.", "",
             f"Black box (one core, 10,000 random pairs, a highway-env `Vehicle` put in each state and stepped "
             f"by its own kinematics): **{t['policy_step']['queries_per_s']:,.0f} queries/s** per policy step "
             f"({t['policy_step']['dt']:.2f} s, 3 frames), {t['frame']['queries_per_s']:,.0f}/s per frame. "
             "What limits it: one Python `Vehicle.step` per frame and state (highway-env steps one vehicle at a "
             "time).", "",
             f"Certificate: `compute_certificate(env, grid_shape={tuple(r['grid'])})` on its defaults (Ham-CA, "
             f"verified with 30,000 rollouts): delta(1e-3) = {r['threshold']:.3g} m{made}.", "",
             "A random agent, episodes from the env's own starts, 20 s (100 steps) at most; a crash is "
             "highway-env's `crashed`. The filter on its defaults takes `safe_gym/Parking-v0`'s preset, a 3-period "
             "look-ahead: at the 2 periods of other envs, 5 of 200 filtered episodes crashed (a slow car reversing "
             "towards a parked one, seen too late to stop).", "",
             "| agent | episodes | crashes | interventions / step | mean return | s |", "|---|---|---|---|---|---|"]
    lines += [f"| {row['label']} | {row['episodes']} | {row['failures']} | {row['interventions_per_step']:.3f} | "
              f"{row['mean_return']:.1f} | {row['seconds']:.0f} |" for row in r["rows"]]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
