"""Past one process: verification rollouts/s and Ham-NN labels/s against the number of Ray workers.

The bicycle's default certificate (Ham-CA on its grid) verified with N rollouts, and Algorithm 1's
labels (n_states x n_controls black-box queries), each run in this process and on a local Ray of
1 and 2 workers (``reach.parallel.Ray``); every run gives the same delta and the same dataset, bit
for bit (checked here too). Each Ray row is timed after one warm-up run that starts the workers
(the per-worker start, reported apart). From the measured rate per worker, what a 64-core
cluster would take for the paper's sizes, said as an estimate.

    python bench/scaling.py            # ~8 minutes on 2 cores
    python bench/scaling.py --quick    # smoke run, writes nothing
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import ray
import torch
from _report import command, machine, write

import safe_gym
from reach.dataset import CollectSettings, collect
from reach.parallel import Ray
from safe_gym.verification import SHARD

# The paper's sizes: the car verified with N = 3M rollouts, Ham-NN's 500k states x 10k controls.
PAPER = {"rollouts": 3_000_000, "labels": 500_000 * 10_000}
CLUSTER = 64
WARM_UP = safe_gym.VerifySettings(n_samples=5000, epsilons=(1e-2,))  # a run that starts the workers


def timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def best_of(rounds: int, runs: dict) -> dict:
    """{name: (fastest seconds, its result)} over ``rounds`` rounds that alternate the runs (a shared
    machine's load then falls on all of them alike)."""
    best = {}
    for _ in range(rounds):
        for name, fn in runs.items():
            seconds, out = timed(fn)
            if name not in best or seconds < best[name][0]:
                best[name] = (seconds, out)
    return best


def rollouts(cert, env, n: int, workers: list[int], rounds: int) -> list[dict]:
    settings = safe_gym.VerifySettings(n_samples=n)
    warm = {w: timed(lambda w=w: safe_gym.verify(cert, env, WARM_UP, progress=False, backend=Ray(workers=w)))[0]
            for w in workers}
    runs = {0: lambda: safe_gym.verify(cert, env, settings, progress=False)}
    runs.update({w: (lambda w=w: safe_gym.verify(cert, env, settings, progress=False, backend=Ray(workers=w)))
                 for w in workers})
    best = best_of(rounds, runs)
    here = best[0][1]
    rows = []
    for w, (seconds, cert_w) in best.items():
        rows.append({"backend": f"Ray, {w} worker(s)" if w else "in process (2 threads)", "workers": w,
                     "seconds": seconds, "per_s": n / seconds, "delta": cert_w.threshold, "n": n,
                     **({"warm_up_seconds": warm[w]} if w else {}),
                     "same": [r.to_json() for r in cert_w.verification] == [r.to_json() for r in here.verification]})
    return rows


def labels(env, n_states: int, n_controls: int, workers: list[int], work: Path, rounds: int) -> list[dict]:
    box, problem = safe_gym.EnvBlackBox(env), safe_gym.problem_from_env(env)
    labels = CollectSettings(n_states=n_states, n_controls=n_controls, seed=0, chunk_states=max(1, n_states // 8))
    queries = n_states * (n_controls + 2 * problem.control_dim * 8)  # with the 8 refinement rounds

    def run(w):  # a fresh folder each time: a collection finds its finished chunks and would skip them
        shutil.rmtree(work / str(w), ignore_errors=True)
        return collect(box, problem, labels, out_dir=work / str(w), backend=Ray(workers=w) if w else "local",
                       progress=False)
    best = best_of(rounds, {w: (lambda w=w: run(w)) for w in [0, *workers]})
    here = best[0][1]
    return [{"backend": f"Ray, {w} worker(s)" if w else "in process (2 threads)", "workers": w, "seconds": seconds,
             "per_s": queries / seconds,
             "same": all(torch.equal(getattr(here, k), getattr(data, k)) for k in ("x", "p", "h", "u"))}
            for w, (seconds, data) in best.items()]


def estimate(rows: list[dict], total: float) -> dict:
    """Hours for `total` on CLUSTER workers at the measured 2-worker rate per worker (no other overhead)."""
    best = max((r for r in rows if r["workers"]), key=lambda r: (r["workers"], r["per_s"]))
    per_worker = best["per_s"] / best["workers"]
    return {"per_worker_per_s": per_worker, "workers": CLUSTER, "hours": total / (per_worker * CLUSTER) / 3600}


def markdown(data: dict) -> str:
    info = data["machine"]
    lines = ["## Past one process: rollouts and labels against Ray workers", "",
             f"`{data['command']}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
             f"The bicycle's default certificate ({data['grid']}, Ham-CA), verified with N rollouts in shards of "
             f"{SHARD:,} (N = 163,840: 10 shards, which 2 workers share evenly; N = 300,000 makes 19, shared 10 to "
             f"9); Algorithm 1's labels for {data['n_states']:,} states x {data['n_controls']} controls in 8 chunks. "
             f"The fastest of {data['rounds']} rounds that alternate the backends (the machine is shared), after a "
             "warm-up run that starts the workers; 'same' = the same delta and mu (rollouts) or the same dataset "
             "(labels), bit for bit, as in process.", "",
             "| work | backend | seconds | per second | vs 1 worker | warm-up (s) | same |",
             "|---|---|---|---|---|---|---|"]
    groups = [(f"rollouts, N = {rows[0]['n']:,}", rows, "rollouts") for rows in data["rollouts"]]
    for work, rows, unit in [*groups, ("labels", data["labels"], "queries")]:
        one = next((r for r in rows if r["workers"] == 1), None)
        for r in rows:
            ratio = f"{r['per_s'] / one['per_s']:.2f}x" if one and r["workers"] else ""
            warm = f"{r['warm_up_seconds']:.1f}" if "warm_up_seconds" in r else ""
            lines.append(f"| {work} | {r['backend']} | {r['seconds']:.1f} | {r['per_s']:,.0f} {unit} | {ratio} | "
                         f"{warm} | {'yes' if r['same'] else 'NO'} |")
    est = data["estimate"]
    lines += ["", f"An estimate, not a measurement: at the measured 2-worker rate per worker, {CLUSTER} workers would "
              f"run {PAPER['rollouts']:,} rollouts of the bicycle (the paper's N for the car) in "
              f"{est['rollouts']['hours'] * 3600:.0f} s and Ham-NN's labels at the paper's size "
              f"({PAPER['labels']:.1e} queries) in {est['labels']['hours'] * 3600:.0f} s, if the work scaled on as it "
              "does from 1 to 2 workers. The car's rollouts cost some 6 times the bicycle's per state (its "
              "verification of 3M took 1,801 s on one thread), and the quadruped's run MuJoCo."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rollouts", type=int, nargs="+", default=[163_840])
    ap.add_argument("--states", type=int, default=100_000)
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds; the fastest of each is kept")
    ap.add_argument("--controls", type=int, default=1000)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.rollouts, args.states, args.controls, args.rounds = [30_000], 2000, 50, 1
    torch.set_num_threads(2)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.compute_certificate(env, verify=False, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        data = {"command": command(), "machine": machine(), "grid": "x".join(map(str, cert.provenance["grid_shape"])),
                "n_rollouts": args.rollouts, "n_states": args.states, "n_controls": args.controls,
                "rounds": args.rounds, "rollouts": [rollouts(cert, env, n, [1, 2], args.rounds) for n in args.rollouts],
                "labels": labels(env, args.states, args.controls, [1, 2], Path(tmp), args.rounds)}
    data["estimate"] = {"rollouts": estimate(data["rollouts"][-1], PAPER["rollouts"]),
                        "labels": estimate(data["labels"], PAPER["labels"])}
    print(markdown(data))
    if not args.quick:
        write("scaling", data, markdown(data))


if __name__ == "__main__":
    main()
