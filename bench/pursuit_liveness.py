"""What an obstacle-blind pursuer needs besides safety: a study of the bicycle's goals under a filter.

    python bench/pursuit_liveness.py --episodes 20
    python bench/pursuit_liveness.py --grid 11x11x11x11x11 --samples 30000 --episodes 20

The default filter admits the pursuer until only braking keeps V >= delta; a car with no reverse
gear that brakes in front of the obstacle stays there (bench/filter.py: 0 % goals). This study
tries the opposite order on the same certificate, as an experiment, not a package rule:

- admission by a look-ahead whose continuations are full-lock steering holds at constant speed
  (``Lookahead(depth, candidates=[[0, -2], [0, 2]])``): the agent's action is refused as soon as
  steering alone, held ``depth`` periods, would leave V >= delta, which is earlier than braking;
- an intervention that changes the throttle only where no steering does (``SteerFirst`` below:
  the agent's throttle with the steering rates nearest the agent's first, then throttles further
  from the agent's, the certificate's action where none is admitted).

The certificate: Ham-CA on ``--grid``, verified with ``--samples`` rollouts (delta at 1e-3,
bench/delta_samples.py). ``--work-dir`` keeps it, so that a rerun reads it back.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _report
import numpy as np
import torch

SPEEDS = (2.0, 4.0)


class SteerFirst:
    """An intervention rule (safe_gym.filters' protocol) for a car: throttle changes dearer
    than any steering change, so the filter turns before it brakes."""

    predicts = True

    def __init__(self, nodes: int = 9) -> None:
        self.nodes = nodes

    def check(self, look) -> None:
        from safe_gym.filters import CertificateAction

        self.fallback = CertificateAction()
        space = look.env.action_space
        self._low, self._high = space.low.astype(np.float64), space.high.astype(np.float64)

    def action(self, look, moment) -> np.ndarray:
        agent = moment.agent.astype(np.float64)
        a = np.unique(np.append(np.linspace(self._low[0], self._high[0], self.nodes), agent[0]))
        w = np.unique(np.append(np.linspace(self._low[1], self._high[1], self.nodes), agent[1]))
        grid = np.stack([g.ravel() for g in np.meshgrid(a, w, indexing="ij")], 1)
        grid = grid[np.lexsort((np.abs(grid[:, 1] - agent[1]), np.round(np.abs(grid[:, 0] - agent[0]), 9)))]
        k = look.admit.first_admitted(look, moment, grid)
        return grid[k].copy() if k is not None else self.fallback.action(look, moment)

    def reset(self) -> None:
        pass

    def passed(self) -> None:
        pass


def certificate(env, grid, samples, work_dir):
    import safe_gym

    path = None if work_dir is None else Path(work_dir) / f"bicycle_{'x'.join(map(str, grid))}_{samples}"
    if path is not None and path.exists():
        return safe_gym.Certificate.load(path, env), 0.0
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver(grid), verify=False, progress=False)
    cert = safe_gym.verify(cert, env, safe_gym.VerifySettings(n_samples=samples), progress=False)
    if path is not None:
        cert.save(path)
    return cert, time.perf_counter() - start


def main() -> None:
    import gymnasium as gym
    from filter import pursue, pursuer

    import safe_gym
    from safe_gym.filters import Lookahead

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", default="21x21x11x21x7")
    ap.add_argument("--samples", type=int, default=300_000)
    ap.add_argument("--depth", type=int, default=20, help="control periods of the steering holds")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--work-dir", default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.episodes < 1 or args.depth < 1:
        ap.error("--episodes and --depth must be positive")
    torch.set_num_threads(args.threads)
    grid = tuple(int(n) for n in args.grid.split("x"))
    env = gym.make("safe_gym/Bicycle-v0", max_episode_steps=600)  # 30 s
    cert, certify_s = certificate(env, grid, args.samples, args.work_dir)
    holds = [[0.0, float(env.action_space.low[1])], [0.0, float(env.action_space.high[1])]]
    rules = {"defaults": {}, f"steer first, {args.depth}-period steering holds":
             {"admit": Lookahead(depth=args.depth, candidates=holds), "intervene": SteerFirst()}}
    rows = []
    for speed in SPEEDS:
        for name, kw in rules.items():
            start = time.perf_counter()
            row = pursue(safe_gym.SafetyFilterWrapper(env, cert, **kw), pursuer(env, speed), args.episodes,
                         f"pursuit at {speed:g} m/s, {name}")
            rows.append(dict(row, seconds=time.perf_counter() - start))
            print(rows[-1], flush=True)
    meta = dict(command=_report.command(), machine=_report.machine())
    lines = ["## Goals of an obstacle-blind pursuer: the default filter against a steer-first experiment", "",
             f"`{meta['command']}`, {meta['machine']['date']} ({meta['machine']['cpu']}, "
             f"{meta['machine']['torch_threads']} threads). Certificate: Ham-CA on {args.grid}, verified with "
             f"{args.samples:,} rollouts: delta(1e-3) = {cert.threshold:.4f} ({certify_s:.0f} s; 0: read back). "
             f"The env's starts, seeds 0 to {args.episodes - 1}, 30 s at most.", "",
             "| agent, filter | failures | goals | time to goal (s) | interventions / step | run (s) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        goal_s = "" if r["goal_seconds"] is None else f"{r['goal_seconds']:.1f}"
        lines.append(f"| {r['label']} | {r['failures']} | {100 * r['goal_rate']:.0f} % | {goal_s} | "
                     f"{r['interventions_per_step']:.3f} | {r['seconds']:.0f} |")
    page = "\n".join(lines + [""])
    _report.write("pursuit_liveness", dict(meta, grid=args.grid, samples=args.samples, depth=args.depth,
                                           threshold=cert.threshold, rows=rows), page)
    print(page)


if __name__ == "__main__":
    main()
