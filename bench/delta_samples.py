"""How many verification rollouts the bicycle's delta needs: delta(eps) against N.

    python bench/delta_samples.py
    python bench/delta_samples.py --grids 11x11x11x11x11 21x21x11x21x7 --samples 30000 100000 300000

At beta = 1e-10 the exact rule keeps k violations in S = {V > delta}, k the largest count whose
bound stays within eps (METHOD.md 6.3): at eps = 1e-3 that is k = 2 with N = 30,000 (what
``compute_certificate`` verifies with, VERIFY_SAMPLES) and k = 196 with N = 300,000 (the paper's
code). delta is then the (k+1)-th largest V among the failed rollouts, so a larger N reaches
further down their tail. For each grid: ``compute_certificate`` (Ham-CA, unverified), the
largest N's rollouts once (seed 0, the safe action held one 50 ms control period), and delta and
mu from their first N for every N asked; beside them the share of the env's starts from which a
full-lock turning circle keeps 2.5 m + delta from the obstacle's centre (``bench/filter.py``'s
bound on the goals of any filter that keeps V >= delta). An N too small to certify an epsilon at all
(23,015 at 1e-3) reads delta = inf there: nothing certified.
"""

from __future__ import annotations

import argparse
import time

import _report
import torch

EPSILONS = (1e-2, 1e-3)
BETA = 1e-10


def one(grid: tuple[int, ...], sizes: list[int]) -> dict:
    import gymnasium as gym
    from filter import feasible_share

    import safe_gym
    from reach.verify import select_delta
    from safe_gym.verification import VerifySettings, rollout_samples

    env = gym.make("safe_gym/Bicycle-v0")
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver(grid), verify=False, progress=False)
    solve_s = time.perf_counter() - start
    start = time.perf_counter()
    values, costs, _ = rollout_samples(cert, env, VerifySettings(max(sizes), seed=0), progress=False)
    rollout_s = time.perf_counter() - start
    v, j = values.numpy(), costs.numpy()
    rows = []
    for n in sizes:
        picked = {eps: select_delta(v[:n], j[:n], eps, BETA) for eps in EPSILONS}
        strict = picked[min(EPSILONS)]
        rows.append({"n": n, "k": strict.k, "delta": {str(e): r.delta for e, r in picked.items()},
                     "mu": {str(e): r.mu for e, r in picked.items()},
                     "feasible_share": feasible_share(max(strict.delta, 0.0)),
                     "rollout_seconds": rollout_s * n / max(sizes)})
        print(grid, rows[-1], flush=True)
    return {"grid": "x".join(map(str, grid)), "solve_seconds": solve_s, "rows": rows}


def markdown(result: list[dict], meta: dict) -> str:
    lines = ["## How many verification rollouts the bicycle's delta needs", "",
             f"`{meta['command']}`, {meta['machine']['date']} ({meta['machine']['cpu']}, "
             f"{meta['machine']['torch_threads']} threads). `compute_certificate(env, solver=GridSolver(grid))` "
             "(Ham-CA, unverified), then the verification's rollouts (seed 0, the safe action held one 50 ms "
             f"period) once at the largest N; delta and mu from the first N of them, beta = {BETA:g}, the "
             "exact rule (k: the violations kept in S at 1e-3). Feasible: the env's starts from which a "
             "full-lock circle keeps 2.5 m + delta(1e-3) from the obstacle's centre, the most goals any filter "
             "keeping V >= delta can reach (`bench/filter.py`). Rollout seconds: the largest N's time, pro rata.",
             "", "| grid (solve s) | N | k | delta(1e-2) | delta(1e-3) | mu(1e-2) | mu(1e-3) | feasible "
             "| rollouts (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for g in result:
        for r in g["rows"]:
            d, m = r["delta"], r["mu"]
            lines.append(f"| {g['grid']} ({g['solve_seconds']:.0f}) | {r['n']:,} | {r['k']} | {d['0.01']:.3f} | "
                         f"{d['0.001']:.3f} | {m['0.01']:.2f} % | {m['0.001']:.2f} % | "
                         f"{100 * r['feasible_share']:.1f} % | {r['rollout_seconds']:.0f} |")
    return "\n".join(lines + [""])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", nargs="+", default=["11x11x11x11x11", "21x21x11x21x7"])
    ap.add_argument("--samples", nargs="+", type=int, default=[30_000, 100_000, 300_000])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if min(args.samples) < 1:
        ap.error(f"--samples must be positive counts, got {args.samples}")
    torch.set_num_threads(args.threads)
    result = [one(tuple(int(n) for n in g.split("x")), sorted(args.samples)) for g in args.grids]
    meta = dict(command=_report.command(), machine=_report.machine())
    page = markdown(result, meta)
    _report.write("delta_samples", dict(meta, grids=result), page)
    print(page)


if __name__ == "__main__":
    main()
