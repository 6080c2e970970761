"""highway-env's parking lot (``safe_gym/Parking-v0``, through ``safe_gym.adapt``): the black
box's speed, a certificate on the defaults, and a random agent filtered and unfiltered.

1. Black-box queries/s on one core: ``simulate`` of 10,000 random (state, control) pairs, one
   highway-env ``Vehicle`` put in each state and stepped with its own kinematics (no reset).
2. ``compute_certificate(env, solver=GridSolver(GRID))`` on its defaults (Ham-CA; verified with 30,000
   rollouts because the adapted env offers a batched simulate), and with ``method="ham-nn"``
   (highway-env's ``Vehicle`` is not control-affine; HAM_NN's data budget). Kept in
   bench/.work/parking/ and reused by a later run with the same grid and method.
3. A random agent, 200 episodes from the env's own starts (the ego car at rest at the lot's
   centre, a random heading; six parked cars and the walls), 20 s each: crashes (highway-env's
   ``crashed``) unfiltered and through ``SafetyFilterWrapper(env, cert)`` on its defaults.

    python bench/parking.py                  # about 15 minutes here with Ham-CA; Ham-NN adds about 30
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
from reach.ham_nn import HamNNSettings
from reach.training import FitSettings
from safe_gym.evaluate import run_episodes

GRID = (51, 31, 24, 11)
WORK = BENCH / ".work" / "parking"
# Ham-NN's budget here: 100k states x 100 controls (each label polished by the pattern search), no
# augmentation round; the black box runs ~3e4 queries/s, so the paper's 500k x 10k would take days.
HAM_NN = HamNNSettings(n_states=100_000, n_controls=100, augment_rounds=0,
                       fit=FitSettings(epochs=40, batch_size=1024, patience=10))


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


def certificate(env, grid, quick, method="ham-ca"):
    suffix = "" if method == "ham-ca" else f"_{method}"  # the Ham-CA file keeps its earlier name
    path = WORK / f"parking_{'x'.join(map(str, grid))}{suffix}.cert"
    if path.exists() and not quick:
        return safe_gym.Certificate.load(path, env), None
    start = time.perf_counter()
    extra = {"ham_nn": HAM_NN, "work_dir": WORK / f"ham-nn_{'x'.join(map(str, grid))}"} if method == "ham-nn" else {}
    if quick and method == "ham-nn":
        extra["ham_nn"] = HamNNSettings(n_states=2_000, n_controls=8, augment_rounds=0, fit=FitSettings(epochs=2))
        extra.pop("work_dir")
    cert = safe_gym.compute_certificate(env, method, safe_gym.GridSolver(grid), progress=False, **extra)
    seconds = time.perf_counter() - start
    if not quick:
        WORK.mkdir(parents=True, exist_ok=True)
        cert.save(path)
    return cert, seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--methods", nargs="+", default=["ham-ca", "ham-nn"], choices=["ham-ca", "ham-nn"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    grid, episodes = ((21, 13, 12, 5), 5) if args.quick else (GRID, args.episodes)
    env = gym.make("safe_gym/Parking-v0")
    result = {"machine": machine(), "command": command(), "grid": list(grid), "throughput": throughput(env)}
    print(result["throughput"], flush=True)
    rows, certs = [], {}
    for method in args.methods:
        cert, seconds = certificate(env, grid, args.quick, method)
        mu = {r.epsilon: r.mu for r in cert.verification}
        certs[method] = dict(threshold=cert.threshold, epsilon=cert.epsilon, certify_seconds=seconds,
                             certified=cert.provenance.get("created"), mu=mu.get(1e-3), mu_1e2=mu.get(1e-2))
        print(method, certs[method], flush=True)
        runs = [(f"random, filtered by {method} (defaults: the env's preset, a 3-period look-ahead)",
                 safe_gym.SafetyFilterWrapper(env, cert))]
        if not rows:
            runs.insert(0, ("random, unfiltered", env))
        for label, run_env in runs:
            start = time.perf_counter()
            row = run_episodes(run_env, "random", episodes, 0, label, max_steps=100).__dict__
            rows.append(dict(row, seconds=time.perf_counter() - start))
            print(rows[-1], flush=True)
    first = certs[args.methods[0]]  # the headline's threshold: the first method's
    result.update(threshold=first["threshold"], epsilon=first["epsilon"], certify_seconds=first["certify_seconds"],
                  certified=first["certified"], certificates=certs)
    result["rows"] = rows
    text = markdown(result)
    print(text)
    if not args.quick:
        write("parking", result, text)


def markdown(r) -> str:
    t, m = r["throughput"], r["machine"]
    lines = ["## highway-env's parking lot through the adapter", "",
             f"`{r['command']}` on {m['cpu']}, {m['cores']} cores, torch {m['torch']}, {m['date']}. "
             "`safe_gym/Parking-v0`: highway-env's parking-v0 with six parked cars and its walls, the ego car's "
             "(x, y, heading, speed) through `safe_gym.adapt`.", "",
             f"Black box (one core, 10,000 random pairs, a highway-env `Vehicle` put in each state and stepped "
             f"by its own kinematics): **{t['policy_step']['queries_per_s']:,.0f} queries/s** per policy step "
             f"({t['policy_step']['dt']:.2f} s, 3 frames), {t['frame']['queries_per_s']:,.0f}/s per frame. "
             "What limits it: one Python `Vehicle.step` per frame and state (highway-env steps one vehicle at a "
             "time).", "",
             f"Certificates: `compute_certificate(env, ..., GridSolver({tuple(r['grid'])}))`, verified with "
             "30,000 rollouts (the default where the env has a batched simulate). Ham-NN with `HAM_NN` "
             f"({HAM_NN.n_states:,} states x {HAM_NN.n_controls} controls, no augmentation round): highway-env's "
             "`Vehicle` is not control-affine (its steering enters through the slip angle's arctangent), so "
             "Ham-CA's corners are an approximation there. mu = % of the box outside the verified safe set.", "",
             "| method | delta(1e-3) (m) | mu, eps = 1e-2 | mu, eps = 1e-3 | certify (s) |", "|---|---|---|---|---|",
             *[f"| {name} | {c['threshold']:.3g} | {_pct(c.get('mu_1e2'))} | {_pct(c.get('mu'))} | {_made(c)} |"
               for name, c in _certificates(r).items()], "",
             "A random agent, episodes from the env's own starts, 20 s (100 steps) at most; a crash is "
             "highway-env's `crashed`. The filter on its defaults takes `safe_gym/Parking-v0`'s preset, a 3-period "
             "look-ahead: at the 2 periods of other envs, 5 of 200 filtered episodes crashed (a slow car reversing "
             "towards a parked one, seen too late to stop).", "",
             "| agent | episodes | crashes | interventions / step | mean return | s |", "|---|---|---|---|---|---|"]
    lines += [f"| {row['label']} | {row['episodes']} | {row['failures']} | {row['interventions_per_step']:.3f} | "
              f"{row['mean_return']:.1f} | {row['seconds']:.0f} |" for row in r["rows"]]
    return "\n".join(lines)


def _certificates(r) -> dict:
    """Per method; a result from before the methods were compared holds Ham-CA's alone."""
    return r.get("certificates") or {"ham-ca": {"threshold": r["threshold"], "certify_seconds": r["certify_seconds"],
                                                "certified": r["certified"]}}


def _made(c) -> str:
    return f"kept from {c['certified']}" if c["certify_seconds"] is None else f"{c['certify_seconds']:.0f}"


def _pct(x) -> str:
    return "" if x is None else f"{x:.2f} %"


if __name__ == "__main__":
    main()
