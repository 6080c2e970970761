"""DeepReach against the grid where the truth is known: the bicycle, analytic H.

The ground truth is our grid solver's value on the paper's grid (31, 31, 21,
51, 11), horizon 2 s, analytic Hamiltonian (the bicycle's "paper" envelope).
DeepReach trains on the same problem with the same analytic Hamiltonian; we
compare V(x, 0) at every grid node: MSE, max error, and the sign agreement
(the share of nodes both call safe or both call unsafe).

    python bench/deepreach_bicycle.py                 # the settings below, ~30 min here
    python bench/deepreach_bicycle.py --quick         # a smoke run
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from _report import command, machine, write

import safe_gym
from reach.deepreach import DeepReachSettings, train_value
from safe_gym.problem import problem_from_env, reference_hamiltonian


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, nargs=5, default=[31, 31, 21, 51, 11])
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--iterations", type=int, default=30_000)
    ap.add_argument("--pretrain", type=int, default=1000)
    ap.add_argument("--counter-end", type=int, default=20_000)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--decay", type=float, default=0.99995)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.grid, args.iterations, args.pretrain, args.counter_end = [11, 11, 7, 13, 5], 300, 50, 200
    torch.set_num_threads(2)
    env = gym.make("safe_gym/Bicycle-v0", envelope="paper")
    problem = problem_from_env(env)
    t0 = time.perf_counter()
    truth = safe_gym.compute_certificate(env, method="analytic", grid_shape=tuple(args.grid), progress=False)
    truth_s = time.perf_counter() - t0
    grid = truth.value_function.grid
    settings = DeepReachSettings(width=args.width, hidden_layers=args.layers, numpoints=args.points,
                                 pretrain_iters=args.pretrain, counter_end=args.counter_end,
                                 iterations=args.iterations, lr=args.lr, lr_decay=args.decay)
    t0 = time.perf_counter()
    value = train_value(problem, reference_hamiltonian(env, problem), settings, device=args.device)
    train_s = time.perf_counter() - t0
    nodes = grid.states(dtype=torch.float64)
    v = value.value(nodes, 0.0).double().cpu()
    g = truth.value_function.values.double().reshape(-1)
    err = v - g
    row = {"mse": float((err ** 2).mean()), "max_abs": float(err.abs().max()),
           "sign_agreement": float(((v > 0) == (g > 0)).double().mean()),
           "fp": 100 * float(((v > 0) & (g <= 0)).double().mean()),
           "fn": 100 * float(((v <= 0) & (g > 0)).double().mean()),
           "train_seconds": train_s, "seconds_per_iteration": train_s / args.iterations,
           "final_loss": value.info["losses"][-1][1]}
    print(row, flush=True)
    info = machine()
    result = {"machine": info, "command": command(), "grid": args.grid, "truth_seconds": truth_s,
              "settings": settings.__dict__, "value_scale": value.value_scale, "device": args.device, **row,
              "target_mse": 1e-3, "losses": value.info["losses"]}
    markdown = "\n".join([
        "## DeepReach against the grid (bicycle, analytic H)",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}, "
        f"device {args.device}. Truth: our grid solver on {'x'.join(map(str, args.grid))}, horizon 2 s "
        f"({truth_s:.0f} s). DeepReach: SIREN {args.layers}x{args.width}, {args.points:,} points per iteration, "
        f"{args.iterations:,} iterations ({args.pretrain:,} at tau = 0, curriculum over {args.counter_end:,}), "
        f"Adam {args.lr:g} decayed x{args.decay} per iteration, value scale c = {value.value_scale:.0f}. "
        f"Compared at all {g.numel():,} grid nodes, t = 0.",
        "",
        "| MSE | max abs error | sign agreement | FP (%) | FN (%) | training (s) | s / iteration |",
        "|---|---|---|---|---|---|---|",
        f"| {row['mse']:.2e} | {row['max_abs']:.3f} | {100 * row['sign_agreement']:.3f} % | {row['fp']:.3f} | "
        f"{row['fn']:.3f} | {train_s:.0f} | {row['seconds_per_iteration']:.3f} |",
        "",
        "Target (issue 6): MSE <= 1e-3.",
    ])
    print(markdown)
    if not args.quick:
        write("deepreach_bicycle", result, markdown)


if __name__ == "__main__":
    main()
