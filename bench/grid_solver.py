"""The bicycle BRT on a grid: our torch solver against hj_reachability (JAX, CPU).

Same problem, same lattice, same machine, one run: the paper's avoid problem
(failure disc of radius 2.5, horizon 2 s, "high" accuracy = WENO3 + TVD-RK3,
CFL 0.75, BRT rule) with the analytic Hamiltonian, on

1. an agreement grid (default (23, 23, 15, 31, 9)), float32 and float64:
   max |V_ours - V_hj|, MSE, sign agreement where |V_hj| > 1e-3;
2. the paper's grid (31, 31, 21, 51, 11): wall time (setup, compilation and
   every step included), steps, peak memory, max |dV| against hj, for our
   compiled solve with the analytic and with the Ham-CA Hamiltonian (black-box
   corner queries), and our eager solve timed over a few steps.

Each solve runs in its own process, so peak memory (ru_maxrss) is its own.
Needs hj_reachability (`pip install hj-reachability`, which brings JAX).

    python bench/grid_solver.py                 # everything (about 40 minutes here)
    python bench/grid_solver.py --quick         # small grids only, a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _report import add_device, command, machine, write

HERE = Path(__file__).resolve().parent
PAPER_GRID = (31, 31, 21, 51, 11)
PAPER_MINUTES = {"ground truth (hj_reachability, paper)": 45, "Ham-CA (paper)": 90}


def worker(args) -> None:
    """One solve in this process; values to args.out (.npy), figures to stdout (JSON)."""
    shape = tuple(args.shape)
    if args.worker == "hj":
        import jax

        if args.dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        from hj_reference import solve_bicycle

        values, seconds = solve_bicycle(shape, horizon=args.horizon)
        extra = {}
    else:
        import gymnasium as gym
        import torch

        import safe_gym
        from reach.grid import Grid, RunSettings, SolverSettings, solve
        from reach.hamiltonian import CornerHamiltonian

        # The paper's system: vehicle limits outside the box, so the black box follows
        # the equations hj_reachability solves at every grid node (faces included).
        env = gym.make("safe_gym/Bicycle-v0", envelope="paper")
        problem = safe_gym.problem_from_env(env)
        if args.hamiltonian == "analytic":
            ham = safe_gym.reference_hamiltonian(env, problem)
        else:
            ham = CornerHamiltonian(safe_gym.EnvBlackBox(env), problem)
        grid = Grid(problem.state_box.low, problem.state_box.high, shape, periodic_dims=problem.periodic_dims)
        horizon = args.horizon
        start = time.perf_counter()
        settings = SolverSettings.with_accuracy("high", boundary=args.boundary)
        run = RunSettings(compile=bool(args.compile), dtype=getattr(torch, args.dtype), device=args.device)
        result = solve(grid, ham, problem.failure_margin, horizon, settings=settings, run=run, progress=False)
        seconds = time.perf_counter() - start
        values = result.values.numpy()
        extra = {k: result.info[k] for k in ("steps", "dt", "setup_seconds")}
    np.save(args.out, values)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # KiB -> GiB
    print(json.dumps({"seconds": seconds, "peak_gib": peak, **extra}))


def run(solver, shape, dtype="float32", horizon=2.0, hamiltonian="analytic", compile=True,
        boundary="continuous", tmp=None, device="cpu"):
    out = Path(tmp) / f"{solver}-{hamiltonian}-{'x'.join(map(str, shape))}-{dtype}-{compile}-{horizon}-{boundary}.npy"
    cmd = [sys.executable, str(HERE / "grid_solver.py"), "--worker", solver, "--shape", *map(str, shape),
           "--dtype", dtype, "--horizon", str(horizon), "--hamiltonian", hamiltonian, "--out", str(out),
           "--boundary", boundary]
    if solver == "ours":  # hj_reachability runs on JAX's own device
        cmd += ["--device", device]
    if compile:
        cmd.append("--compile")
    # A fresh compiler cache per solve: the times below include a cold torch.compile.
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(Path(tmp) / f"inductor-{out.stem}"))
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE.parent, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    info = json.loads(done.stdout.strip().splitlines()[-1])
    what = "hj_reachability away_from_zero" if solver == "hj" else f"ours {hamiltonian} {boundary}"
    label = f"{what} {'x'.join(map(str, shape))} {dtype} compile={compile}"
    print(f"{label}: {info}", flush=True)
    return np.load(out), info


def compare(ours, ref) -> dict:
    d = np.abs(ours.astype(np.float64) - ref.astype(np.float64))
    mask = np.abs(ref) > 1e-3
    return {"max_abs": float(d.max()), "mse": float((d ** 2).mean()),
            "sign_agreement": float((np.sign(ours[mask]) == np.sign(ref[mask])).mean()),
            "nodes_over_1e-3": int((d > 1e-3).sum())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", choices=["hj", "ours"])
    ap.add_argument("--shape", type=int, nargs="+")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--horizon", type=float, default=2.0)
    ap.add_argument("--hamiltonian", default="analytic", choices=["analytic", "ham-ca"])
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--boundary", default="continuous", choices=["continuous", "away_from_zero"])
    ap.add_argument("--out")
    ap.add_argument("--agreement-grid", type=int, nargs=5, default=[23, 23, 15, 31, 9])
    ap.add_argument("--eager-steps", type=int, default=4, help="steps of the eager solve to time")
    ap.add_argument("--quick", action="store_true")
    add_device(ap)
    args = ap.parse_args()
    if args.worker:
        return worker(args)

    paper = (9, 9, 7, 11, 5) if args.quick else PAPER_GRID
    agree_grid = (11, 11, 9, 15, 7) if args.quick else tuple(args.agreement_grid)
    hj_rule = "away_from_zero"
    with tempfile.TemporaryDirectory() as tmp:
        agreement = {}
        for dtype in ("float32", "float64"):
            ref, _ = run("hj", agree_grid, dtype, tmp=tmp)
            ours, _ = run("ours", agree_grid, dtype, compile=False, boundary=hj_rule, tmp=tmp, device=args.device)
            agreement[dtype] = compare(ours, ref)
        hj_values, hj = run("hj", paper, tmp=tmp)
        solves = {(ham, rule): run("ours", paper, hamiltonian=ham, boundary=rule, tmp=tmp, device=args.device)
                  for rule in ("continuous", hj_rule) for ham in ("analytic", "ham-ca")}
        _, ours = solves["analytic", "continuous"]
        _, eager = run("ours", paper, compile=False, horizon=ours["dt"] * args.eager_steps, tmp=tmp,
                       device=args.device)
    eager_per_step = (eager["seconds"] - eager["setup_seconds"]) / eager["steps"]
    rows = {f"{ham}, {rule}": {**info, "vs_hj": compare(vals, hj_values),
                               "vs_analytic": compare(vals, solves["analytic", rule][0])}
            for (ham, rule), (vals, info) in solves.items()}
    result = {
        "machine": machine(), "command": command(), "paper_grid": paper, "agreement_grid": agree_grid,
        "horizon": 2.0, "accuracy": "high", "agreement": agreement,
        "hj_reachability": {**hj, "steps": ours["steps"]}, "ours_compiled": rows,
        "ours_eager_analytic": {**eager, "per_step_seconds": eager_per_step},
        "ratio": ours["seconds"] / hj["seconds"],
        "ham_ca_ratio": rows["ham-ca, continuous"]["seconds"] / ours["seconds"],
        "paper_minutes": PAPER_MINUTES,
    }
    info = result["machine"]
    a32, a64 = agreement["float32"], agreement["float64"]
    lines = [
        "## Grid solver: the bicycle BRT against hj_reachability",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
        "Bicycle avoid problem, horizon 2 s, accuracy \"high\" (WENO3 + TVD-RK3, CFL 0.75, BRT rule); "
        "each solve in its own process; wall time includes setup and compilation (JAX's, and a cold "
        "torch.compile). Boundary rule: `away_from_zero` is hj_reachability's, `continuous` ours (the default; "
        "the same pad except where the boundary value is within one cell's change of zero, see "
        "`reach.grid.upwind.pad`).",
        "",
        f"Agreement on {'x'.join(map(str, agree_grid))}, analytic Hamiltonian, hj's boundary rule, eager torch:",
        "",
        "| dtype | max abs dV | MSE | sign agreement (abs V_hj > 1e-3) |",
        "|---|---|---|---|",
        f"| float32 | {a32['max_abs']:.2e} | {a32['mse']:.2e} | {a32['sign_agreement']:.6f} |",
        f"| float64 | {a64['max_abs']:.2e} | {a64['mse']:.2e} | {a64['sign_agreement']:.6f} |",
        "",
        f"Paper grid {'x'.join(map(str, paper))} ({int(np.prod(paper)):,} nodes), float32, compiled:",
        "",
        "| solver | Hamiltonian | boundary | wall s | steps | s/step | peak GiB | max abs dV vs hj | "
        "vs our analytic: MSE / max | wall / hj |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| hj_reachability (JAX CPU) | analytic | away_from_zero | {hj['seconds']:.0f} | {ours['steps']} | "
        f"{hj['seconds'] / ours['steps']:.2f} | {hj['peak_gib']:.1f} | - | - | 1 |",
    ]
    for name, r in rows.items():
        ham, rule = name.split(", ")
        per_step = (r["seconds"] - r["setup_seconds"]) / r["steps"]
        versus = "-" if ham == "analytic" else f"{r['vs_analytic']['mse']:.1e} / {r['vs_analytic']['max_abs']:.1e}"
        lines.append(f"| ours | {ham} | {rule} | {r['seconds']:.0f} | {r['steps']} | {per_step:.2f} | "
                     f"{r['peak_gib']:.1f} | {r['vs_hj']['max_abs']:.1e} | {versus} | "
                     f"{r['seconds'] / hj['seconds']:.3f} |")
    lines += [
        f"| ours, eager ({eager['steps']} steps timed) | analytic | continuous | - | - | {eager_per_step:.2f} | "
        f"{eager['peak_gib']:.1f} | - | - | {eager_per_step * ours['steps'] / hj['seconds']:.2f} (per step) |",
        "",
        f"Ratio (ours compiled, analytic, default boundary / hj_reachability): {result['ratio']:.3f}. "
        f"Ham-CA / analytic wall time: {result['ham_ca_ratio']:.2f}. The paper (RTX 3090, hj_reachability): "
        "45 min ground truth, 90 min Ham-CA.",
    ]
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write("grid_solver", result, markdown)


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    main()
