"""The goals of an obstacle-blind pursuer under the bicycle's filter, against the generic rules.

    python bench/pursuit_liveness.py
    python bench/pursuit_liveness.py --episodes 20 --work-dir runs/liveness --processes 2

The generic rules (``Lookahead(depth=2)``, ``NearestAdmissible()``: what an env without a
preset gets) admit the pursuer until only braking keeps V >= delta; a car with no reverse gear
that brakes in front of the obstacle stays there (0 % goals). The bicycle's preset
(``safe_gym.filters.PRESETS["safe_gym/Bicycle-v0"]``, what ``SafetyFilterWrapper(env, cert)``
uses on it) refuses the pursuer while a full-lock turn held for the next 2 m still keeps V >=
delta (``KeepsMoving``) and turns rather than brakes (``NearestAdmissible(weights=(10, 1))``).

Two certificates: ``compute_certificate(env)`` on its defaults (Ham-CA on the bicycle's
``grid_shape``, 21x21x11x21x7, verified with its ``verify_samples``, 300,000 rollouts), and the
defaults before 2026-12-21 for comparison (``--grid`` 11^5, ``--samples`` 30,000: a coarser V and
a delta 8x higher), under the preset only. ``--work-dir`` keeps the second, so that a rerun reads
it back. The share of starts that can get round at all (a full-lock circle clear of the obstacle
by delta, bench/filter.py's ``feasible_share``) is beside each.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _report
import torch

SPEEDS = (2.0, 4.0)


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


RULES = ("generic rules", "the bicycle's preset")


def row(job) -> dict:
    """One row, in a worker: the pursuer at ``speed`` through ``rules`` on the certificate at ``path``."""
    import gymnasium as gym
    from filter import feasible_share, pursue, pursuer

    import safe_gym
    from safe_gym.filters import Lookahead, NearestAdmissible

    path, cert_name, speed, rules, episodes = job
    torch.set_num_threads(1)
    env = gym.make("safe_gym/Bicycle-v0", max_episode_steps=600)  # 30 s
    cert = safe_gym.Certificate.load(path, env)
    kw = {"admit": Lookahead(), "intervene": NearestAdmissible()} if rules == RULES[0] else {}
    start = time.perf_counter()
    filtered = safe_gym.SafetyFilterWrapper(env, cert, **kw)
    out = pursue(filtered, pursuer(env, speed), episodes, f"{speed:g} m/s, {rules}")
    return dict(out, certificate=cert_name, threshold=cert.threshold, feasible=feasible_share(cert.threshold),
                seconds=time.perf_counter() - start)


def main() -> None:
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    import gymnasium as gym

    import safe_gym

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", default="11x11x11x11x11", help="the comparison certificate's grid")
    ap.add_argument("--samples", type=int, default=30_000, help="the comparison certificate's rollouts")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--work-dir", default=None)
    ap.add_argument("--processes", type=int, default=2, help="rows run side by side, one thread each")
    args = ap.parse_args()
    if args.episodes < 1 or args.samples < 1 or args.processes < 1:
        ap.error("--episodes, --samples and --processes must be positive")
    torch.set_num_threads(args.processes)
    grid = tuple(int(n) for n in args.grid.split("x"))
    env = gym.make("safe_gym/Bicycle-v0", max_episode_steps=600)
    start = time.perf_counter()
    default = safe_gym.compute_certificate(env, progress=False)
    certs = {"compute_certificate(env)": (default, time.perf_counter() - start),
             f"{args.grid}, {args.samples:,} rollouts": certificate(env, grid, args.samples, args.work_dir)}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for i, (name, (cert, _)) in enumerate(certs.items()):
            paths[name] = Path(tmp) / f"cert{i}"
            cert.save(paths[name])
        first = next(iter(certs))  # the generic rules on the defaults only: they reach no goal on either
        jobs = [(str(paths[name]), name, speed, rules, args.episodes)
                for name in certs for speed in SPEEDS for rules in RULES if rules == RULES[1] or name == first]
        with ProcessPoolExecutor(args.processes) as pool:
            rows = []
            for r in pool.map(row, jobs):
                rows.append(r)
                print(r, flush=True)
    meta = dict(command=_report.command(), machine=_report.machine())
    lines = ["## Goals of an obstacle-blind pursuer: the bicycle's filter against the generic rules", "",
             f"`{meta['command']}`, {meta['machine']['date']} ({meta['machine']['cpu']}, {args.processes} rows "
             f"side by side, one thread each). The env's starts, seeds 0 to {args.episodes - 1}, 30 s at most. "
             "Certificates: " + "; ".join(f"{k}: delta(1e-3) = {c.threshold:.4f} ({s:.0f} s; 0: read back)"
                                          for k, (c, s) in certs.items()) + ".", "",
             "| certificate | pursuer, filter | failures | goals | starts that can get round | time to goal (s) | "
             "interventions / step | ms / step | run (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        goal_s = "" if r["goal_seconds"] is None else f"{r['goal_seconds']:.1f}"
        lines.append(f"| {r['certificate']} | {r['label']} | {r['failures']} | {100 * r['goal_rate']:.0f} % | "
                     f"{100 * r['feasible']:.0f} % | {goal_s} | {r['interventions_per_step']:.3f} | "
                     f"{1000 * r['seconds'] / max(1, r['steps']):.1f} | {r['seconds']:.0f} |")
    page = "\n".join(lines + [""])
    _report.write("pursuit_liveness", dict(meta, grid=args.grid, samples=args.samples, rows=rows), page)
    print(page)


if __name__ == "__main__":
    main()
