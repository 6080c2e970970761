"""Table I's quadruped row on this machine, and the filter demo.

For Ham-NN (the six commands) and Ham-CA (the four corner commands): learn the
Hamiltonian from visited states of `safe_gym/Quadruped-v0` and their six-command
branches, solve with DeepReach on x_c (8-D, horizon of the env), verify with
conformal prediction through env rollouts (eps = 1e-2, 1e-3, beta = 1e-10), and
report mu_eps beside the paper's row. Then the filter demo: the PD goal seeker
from random starts outside the verified BRT, with and without the
SafetyFilterWrapper at delta(eps = 1e-3): failures, goal rate, time to goal,
and a trajectory plot.

    python bench/quadruped.py              # the defaults below (hours on 2 cores)
    python bench/quadruped.py --quick      # a smoke run
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from _report import BENCH, command, machine, write

import safe_gym
from reach.deepreach import DeepReachSettings
from reach.training import FitSettings
from safe_gym.ham_nn import HamNNSettings
from safe_gym.verification import verify_certificate

PAPER = {"ham-nn": {"mu_1e-2": 6.87, "mu_1e-3": 8.36, "hours": 2.5},
         "ham-ca": {"mu_1e-2": 16.96, "mu_1e-3": 34.01, "hours": 2.0}}
EPSILONS = (1e-2, 1e-3)


def certify(env, method: str, dr: DeepReachSettings, hs: HamNNSettings, samples: int, work: Path) -> tuple:
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, method=method, solver="deepreach", deepreach=dr, ham_nn=hs,
                                        work_dir=work / method)
    row = {"training_seconds": time.perf_counter() - start, **{k: cert.provenance["ham_nn"][k] for k in
                                                              ("collect_seconds", "samples", "solve_seconds")}}
    start = time.perf_counter()
    results = verify_certificate(cert, env, samples, EPSILONS, 1e-10)
    row["verification_seconds"] = time.perf_counter() - start
    for r in results:
        row[f"mu_{r.epsilon:g}"] = r.mu
        row[f"delta_{r.epsilon:g}"] = r.delta
    cert.save(work / f"{method}.cert")
    return cert, row


def episode(env, filtered: bool, max_steps: int) -> dict:
    xs, acted = [], []
    while len(xs) < max_steps:
        action = env.unwrapped.goal_seeking_action()
        _, _, terminated, truncated, info = env.step(action)
        xs.append(env.unwrapped.state[:2].copy())
        acted.append(bool(filtered and info["safety"]["intervened"]))
        if terminated or truncated:
            break
    return {"failed": bool(info["failure"]), "goal": bool(info.get("goal_reached")), "steps": len(xs),
            "path": np.array(xs), "acted": np.array(acted)}


def filter_demo(cert, runs: int, seed: int, max_steps: int = 300) -> dict:
    """PD runs from starts with V > delta, unfiltered and filtered, the same starts."""
    base = gym.make("safe_gym/Quadruped-v0")
    starts, rng = [], np.random.default_rng(seed)
    for _ in range(100 * runs):  # a certificate whose delta excludes every start gets no demo
        _, info = base.reset(seed=int(rng.integers(2 ** 31)))
        if cert.value_at(base.unwrapped.state) > cert.threshold:
            starts.append(info["full_state"])
        if len(starts) == runs:
            break
    if not starts:
        raise RuntimeError(f"no start of 100 x {runs} drawn has V > delta = {cert.threshold:.3g}")
    runs = len(starts)
    out = {}
    for name in ("unfiltered", "filtered"):
        env = gym.make("safe_gym/Quadruped-v0")
        if name == "filtered":
            env = safe_gym.SafetyFilterWrapper(env, cert, outside="pass")
        rows = []
        for full in starts:
            env.reset(options={"full_state": full})
            rows.append(episode(env, name == "filtered", max_steps))
        reached = [r["steps"] * 0.1 for r in rows if r["goal"]]
        out[name] = {"failures": sum(r["failed"] for r in rows), "goal_rate": sum(r["goal"] for r in rows) / runs,
                     "mean_time_to_goal": float(np.mean(reached)) if reached else None, "runs": rows}
    return out


def plot(demo: dict, env, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 5), sharey=True)
    for ax, name in zip(axes, ("unfiltered", "filtered")):
        for c in env.unwrapped.obstacles:
            ax.add_patch(plt.Circle(c, env.unwrapped.obstacle_radius, color="k", alpha=0.3))
        ax.plot(*env.unwrapped.goal, "g*", ms=14)
        for r in demo[name]["runs"][:30]:
            ax.plot(r["path"][:, 0], r["path"][:, 1], color="r" if r["failed"] else "b", lw=0.8)
            if r["acted"].any():
                ax.plot(r["path"][r["acted"], 0], r["path"][r["acted"], 1], "o", color="orange", ms=2)
        ax.set_title(f"{name}: {demo[name]['failures']} failures")
        ax.set_aspect("equal")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=20_000)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--samples", type=int, default=100_000, help="verification samples")
    ap.add_argument("--runs", type=int, default=100, help="filter demo runs")
    ap.add_argument("--work-dir", default="runs/quadruped_bench")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.iterations, args.width, args.points, args.samples, args.runs = 200, 32, 500, 2000, 3
    torch.set_num_threads(args.threads)
    visits = {"n_chunks": 2, "runs_per_chunk": 1, "steps_per_run": 100} if args.quick else {}
    env = gym.make("safe_gym/Quadruped-v0", visits=visits)
    pre = min(1000, args.iterations // 10)
    dr = DeepReachSettings(width=args.width, numpoints=args.points, iterations=args.iterations, pretrain_iters=pre,
                           counter_end=args.iterations - pre, lr=1e-4, lr_decay=0.99995)
    fit = FitSettings(epochs=5 if args.quick else 60, batch_size=1024, patience=10)
    hs = HamNNSettings(fit=fit, control_fit=fit)
    work = Path(args.work_dir)
    rows, certs = {}, {}
    for method in ("ham-nn", "ham-ca"):
        certs[method], rows[method] = certify(env, method, dr, hs, args.samples, work)
        print(method, rows[method], flush=True)
    if not np.isfinite(certs["ham-nn"].threshold):  # too few samples for eps = 1e-3 at this beta
        message = f"delta(1e-3) is infinite with {args.samples:,} samples: no filter demo"
        if args.quick:  # the smoke run's 2,000 samples cannot certify 1e-3 at beta = 1e-10
            print(message)
            return
        raise SystemExit(message)
    demo = filter_demo(certs["ham-nn"], args.runs, seed=0)
    figure = BENCH / "results" / "quadruped_filter.png"
    if not args.quick:
        plot(demo, env, figure)
    info = machine()
    result = {"machine": info, "command": command(), "deepreach": dr.__dict__, **rows, "paper": PAPER,
              "filter": {k: {m: v for m, v in d.items() if m != "runs"} for k, d in demo.items()}}
    lines = [
        "## The quadruped (Table I's row) and its filter demo",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
        f"DeepReach SIREN 3x{args.width}, {args.points:,} points, {args.iterations:,} iterations; verification "
        f"{args.samples:,} env rollouts, beta = 1e-10.",
        "",
        "| method | mu, eps = 1e-2 | mu, eps = 1e-3 | training (s) | verification (s) |",
        "|---|---|---|---|---|",
    ]
    for m, r in rows.items():
        lines.append(f"| {m} | {r['mu_0.01']:.2f} % | {r['mu_0.001']:.2f} % | {r['training_seconds']:.0f} | "
                     f"{r['verification_seconds']:.0f} |")
    lines += ["| Ham-NN, paper (GPU) | 6.87 % | 8.36 % | 9000 | |",
              "| Ham-CA, paper (GPU) | 16.96 % | 34.01 % | 7200 | |",
              "", f"Filter demo ({args.runs} PD runs from starts with V > delta(1e-3)):", "",
              "| | failures | goal rate | mean time to goal (s) |", "|---|---|---|---|"]
    for name, d in demo.items():
        t = d["mean_time_to_goal"]
        lines.append(f"| {name} | {d['failures']} | {d['goal_rate']:.2f} | {'' if t is None else f'{t:.1f}'} |")
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write("quadruped", result, markdown)


if __name__ == "__main__":
    main()
