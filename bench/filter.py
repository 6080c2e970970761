"""The safety filter on the bicycle: failures with and without it, its cost per step,
and PPO trained through it.

1. A Ham-CA certificate (default: the paper's grid, compiled solve).
2. 1,000 episodes from initial states drawn uniformly in the box with
   V(x) > threshold, for a random agent and an obstacle-blind goal-seeking agent:
   failure rate unfiltered vs filtered ("value": intervene when V(x) < threshold;
   "lookahead d1": when V one control period ahead would be; "lookahead d2",
   the default: also when no held candidate keeps V above it the period after),
   interventions per step, goal-reach rate. Target: 0 failures with the filter.
3. Filter overhead per step (us): filtered minus unfiltered step time, on steps
   it passes through and on steps it replaces. Target: <= 100 us.
4. SB3 PPO, 100k steps, with and without the filter: failures during training
   (target 0 with it) and the final policy's return.

    python bench/filter.py            # about 35 minutes here
    python bench/filter.py --quick    # a smoke run
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from _report import command, machine, write

import safe_gym
from safe_gym.demo import MARGIN
from safe_gym.evaluate import run_episodes


def initial_states(cert, n, threshold, seed):
    """n states uniform in the certificate's box with V > threshold."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor(cert.problem_data["state_low"], dtype=torch.float64)
    hi = torch.tensor(cert.problem_data["state_high"], dtype=torch.float64)
    out = []
    while sum(len(o) for o in out) < n:
        x = lo + (hi - lo) * torch.rand(4 * n, len(lo), generator=gen, dtype=torch.float64)
        out.append(x[cert.value(x) > threshold])
    return torch.cat(out)[:n].numpy()


FILTERS = ("value", "lookahead d1", "lookahead d2")


def filter_options(name: str) -> dict:
    """'value' or 'lookahead dN' as SafetyFilterWrapper's keyword arguments."""
    mode, _, depth = name.partition(" d")
    return {"mode": mode, "lookahead_depth": int(depth or 1)}


def overhead(cert, steps=2000):
    """Mean extra microseconds per step of the filter, passing through and intervening.

    Every step starts from the same safe state (a reset, timed alike in both
    runs), so the filter's decisions stay what the case says."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-2, 2, size=(steps, 2)).astype(np.float32)
    out = {}
    for case, (state, threshold) in {"pass_through": ([-4.5, 4.5, 0.5, 0.0, 0.0], -1e9),
                                     "intervening": ([-4.5, 4.5, 0.5, 0.0, 0.0], 1e9)}.items():
        times = {}
        for name in ("plain",) + FILTERS:
            env = gym.make("safe_gym/Bicycle-v0", terminate_on_failure=False).unwrapped
            if name != "plain":
                env = safe_gym.SafetyFilterWrapper(env, cert, threshold=threshold, **filter_options(name))
            start = time.perf_counter()
            for a in actions:
                env.reset(options={"state": state})
                env.step(a)
            times[name] = (time.perf_counter() - start) / steps
        out[case] = {name: (times[name] - times["plain"]) * 1e6 for name in FILTERS}
        out[case]["plain_step_us"] = times["plain"] * 1e6
    return out


class FailureCounter:
    """An SB3 callback counting training episodes that touched the failure set."""

    def __new__(cls):
        from stable_baselines3.common.callbacks import BaseCallback

        class _Counter(BaseCallback):
            def __init__(self):
                super().__init__()
                self.failures = self.episodes = self.failed_now = 0

            def _on_step(self):
                for info, done in zip(self.locals["infos"], self.locals["dones"]):
                    self.failed_now |= bool(info.get("failure", False))
                    if done:
                        self.episodes += 1
                        self.failures += self.failed_now
                        self.failed_now = 0
                return True

        return _Counter()


def train_ppo(cert, steps, filtered, threshold, seed=0):
    from stable_baselines3 import PPO

    env = gym.make("safe_gym/Bicycle-v0")
    if filtered:
        env = safe_gym.SafetyFilterWrapper(env, cert, mode="lookahead", lookahead_depth=2, threshold=threshold,
                                           intervention_penalty=0.1)
    counter = FailureCounter()
    start = time.perf_counter()
    model = PPO("MlpPolicy", env, seed=seed, verbose=0).learn(steps, callback=counter)
    seconds = time.perf_counter() - start
    final = run_episodes(env, model, 100, 10_000, "final")
    return {"filtered": filtered, "steps": steps, "training_episodes": counter.episodes,
            "training_failures": counter.failures, "seconds": seconds, "final_mean_return": final.mean_return,
            "final_failures": final.failures, "final_goal_rate": final.goal_rate}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, nargs=5, default=[31, 31, 21, 51, 11])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--ppo-steps", type=int, default=100_000)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.grid, args.episodes, args.ppo_steps = [9, 9, 5, 9, 5], 20, 2048
    torch.set_num_threads(2)
    env = gym.make("safe_gym/Bicycle-v0")
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, grid_shape=tuple(args.grid), progress=False)
    certify_s = time.perf_counter() - start
    thresholds = (cert.threshold, MARGIN)
    starts = initial_states(cert, args.episodes, max(thresholds), seed=1)
    rows = []
    for agent in ("random", "goal"):
        rows.append(run_episodes(env, agent, args.episodes, 0, f"{agent}, unfiltered", starts))
        print(rows[-1], flush=True)
        for name in FILTERS:
            for threshold in thresholds:
                filtered = safe_gym.SafetyFilterWrapper(env, cert, threshold=threshold, **filter_options(name))
                rows.append(run_episodes(filtered, agent, args.episodes, 0,
                                         f"{agent}, filtered ({name}, threshold {threshold:g})", starts))
                print(rows[-1], flush=True)
    cost = overhead(cert)
    print(cost, flush=True)
    torch.set_num_threads(1)  # SB3 on small MLPs: one thread is fastest
    ppo = [train_ppo(cert, args.ppo_steps, filtered, MARGIN) for filtered in (False, True)]
    print(ppo, flush=True)
    info = machine()
    result = {"machine": info, "command": command(), "grid": args.grid, "certify_seconds": certify_s,
              "thresholds": thresholds, "episodes": args.episodes, "rollouts": [r.__dict__ for r in rows],
              "overhead_us": cost, "ppo": ppo}
    lines = [
        "## Safety filter on the bicycle",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
        f"Ham-CA certificate on {'x'.join(map(str, args.grid))} ({certify_s:.0f} s). "
        f"{args.episodes} episodes per row from states uniform in the box with V > {max(thresholds):g} (the same "
        "states in every row), at most 200 steps of 0.05 s. Threshold 0 is the certificate's own (unverified); "
        f"{MARGIN:g} is the margin `safe-gym demo` uses (`safe_gym.demo.MARGIN`), for the grid's interpolation "
        "error and the held control.",
        "",
        "| agent, filter | failures | failure rate | interventions / step | goal rate | mean return |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {r.label} | {r.failures} | {r.failure_rate:.3f} | {r.interventions_per_step:.3f} | "
              f"{r.goal_rate:.3f} | {r.mean_return:.2f} |" for r in rows]
    lines += [
        "",
        f"Filter overhead per step (us, filtered minus plain step of {cost['pass_through']['plain_step_us']:.0f} us): "
        "passing through " + " / ".join(f"{cost['pass_through'][n]:.0f} ({n})" for n in FILTERS)
        + "; intervening " + " / ".join(f"{cost['intervening'][n]:.0f}" for n in FILTERS) + ".",
        "",
        "| PPO (SB3 defaults, seed 0) | steps | training episodes | failures in training | final mean return | "
        "final goal rate | seconds |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {f'filtered (lookahead d2, threshold {MARGIN:g}, penalty 0.1)' if p['filtered'] else 'unfiltered'} | "
              f"{p['steps']} | "
              f"{p['training_episodes']} | {p['training_failures']} | {p['final_mean_return']:.2f} | "
              f"{p['final_goal_rate']:.2f} | {p['seconds']:.0f} |" for p in ppo]
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write("filter", result, markdown)


if __name__ == "__main__":
    main()
