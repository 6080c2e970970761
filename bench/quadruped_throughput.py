"""The quadruped black box's throughput: MuJoCo transitions per second.

``EnvBlackBox`` on ``safe_gym/Quadruped-v0`` with the full-state hooks: each
transition puts a copy of the env in a full MuJoCo state (qpos, qvel, the
policy's memory), runs one 0.1 s command (two policy steps, ten physics steps)
and reads the full state back. The states are the bodies of random resets
walked a few steps (64 of them, repeated to the batch size), the commands
uniform in the command box. Measured with one
process and with a pool of worker processes (one per core); the ratio is the
pool's gain, in the same run. The paper's Isaac Gym collection (1000 envs x
1000 steps x 7 branches of 5 steps) has no per-transition figure to compare.

    python bench/quadruped_throughput.py            # 4,000 transitions per setting
    python bench/quadruped_throughput.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np
import torch
from _report import command, machine, write

import safe_gym
from envs.quadruped.env import get_full_state, set_full_state


def start_states(n: int, seed: int) -> np.ndarray:
    env = gym.make("safe_gym/Quadruped-v0")
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(n):
        env.reset(seed=int(rng.integers(2 ** 31)))
        for _ in range(int(rng.integers(0, 5))):
            env.step(env.action_space.sample())
        states.append(env.unwrapped.full_state)
    return np.array(states)


def rate(box, x: torch.Tensor, u: torch.Tensor, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        box.step(x, u)
        times.append(time.perf_counter() - start)
    return sorted(len(x) / t for t in times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transitions", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.transitions, args.repeats = 200, 1
    torch.set_num_threads(1)
    env = gym.make("safe_gym/Quadruped-v0")
    x = torch.as_tensor(np.tile(start_states(64, seed=0), (args.transitions // 64 + 1, 1))[:args.transitions])
    gen = torch.Generator().manual_seed(1)
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in (env.action_space.low, env.action_space.high))
    u = lo + (hi - lo) * torch.rand(args.transitions, 2, generator=gen, dtype=torch.float64)
    rows = []
    for workers in (1, args.workers):
        box = safe_gym.EnvBlackBox(env, set_state=set_full_state, get_state=get_full_state, workers=workers)
        box.step(x[:4 * workers], u[:4 * workers])  # starts the pool
        rates = rate(box, x, u, args.repeats)
        box.close()
        rows.append({"workers": workers, "transitions": args.transitions, "per_s_best": rates[-1],
                     "per_s_median": rates[len(rates) // 2]})
        print(rows[-1], flush=True)
    gain = rows[1]["per_s_best"] / rows[0]["per_s_best"]
    info = machine()
    data = {"machine": info, "command": command(), "rows": rows, "pool_gain": gain}
    lines = [
        "## Quadruped black-box throughput (MuJoCo Ant, full-state transitions)",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
        f"{args.transitions:,} transitions of 0.1 s (set full state, 2 policy steps = 10 MuJoCo steps, read back) "
        f"from walked random resets, uniform commands; best and median of {args.repeats} passes.",
        "",
        "| workers | transitions/s (best) | transitions/s (median) |",
        "|---|---|---|",
    ]
    lines += [f"| {r['workers']} | {r['per_s_best']:.0f} | {r['per_s_median']:.0f} |" for r in rows]
    lines += ["", f"Pool gain: x{gain:.2f} with {args.workers} workers (same run)."]
    if not args.quick:
        write("quadruped_throughput", data, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
