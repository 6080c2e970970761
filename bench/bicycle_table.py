"""The paper's bicycle table: Ham-NN and Ham-CA against the analytic ground truth.

All three on the paper's grid (31, 31, 21, 51, 11), horizon 2 s, WENO3 + RK3,
our grid solver (compiled), the bicycle on its "paper" envelope (the black box
is the paper's equations inside the box):

- ground truth: the white-box control-affine Hamiltonian;
- Ham-CA: the 4 control corners, queried through the black box;
- Ham-NN: Algorithm 1 (500k states x 10k controls, Delta = 1 ms, labels
  polished by a pattern search), H_nu trained on them, one augmentation round
  (Remark 1), u_psi; with our support-function H_nu by default.

Metrics over all grid nodes: MSE of V(x, 0) against the ground truth, and FP
= % of nodes called safe (V > 0) that the ground truth calls unsafe (V <= 0);
also FN, the other way. Times: data collection, training, solves.

    python bench/bicycle_table.py              # about an hour here
    python bench/bicycle_table.py --quick      # small sizes, a smoke run
    python bench/bicycle_table.py --mlp        # also the paper's MLP form of H_nu (its solve is slow)
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time

import gymnasium as gym
import torch
from _report import add_device, command, machine, write

import safe_gym
from reach.grid import RunSettings, solve
from reach.ham_nn import HamNNSettings
from reach.training import FitSettings
from safe_gym.problem import problem_from_env

STATE_NAMES = ("x", "y", "v", "theta", "delta")
PAPER = {"ham-nn": {"mse": 4.45e-4, "fp": 4.1e-4, "minutes": {"data": 5, "training": 20, "solve": 45}},
         "ham-ca": {"mse": 1e-12, "fp": 0.0, "minutes": {"solve": 90}}}


def compare(values: torch.Tensor, truth: torch.Tensor) -> dict:
    v, g = values.double(), truth.double()
    n = g.numel()
    return {"mse": float(((v - g) ** 2).mean()), "max_abs": float((v - g).abs().max()),
            "fp": 100 * float(((v > 0) & (g <= 0)).sum()) / n, "fn": 100 * float(((v <= 0) & (g > 0)).sum()) / n,
            "fp_nodes": int(((v > 0) & (g <= 0)).sum())}


DEVICE = "cpu"  # --device: where the solves and the fits run


def certify(env, method, grid, **kw):
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, method, safe_gym.GridSolver(grid), progress=True, device=DEVICE, **kw)
    return cert, time.perf_counter() - start


def ham_nn_row(env, grid, hs: HamNNSettings, truth, seed=0, unshifted=False) -> dict:
    """Ham-NN's row; with ``unshifted``, also the same networks solved with margin 0."""
    with tempfile.TemporaryDirectory() as wd:
        cert, seconds = certify(env, "ham-nn", grid, ham_nn=hs, work_dir=wd, seed=seed)
    info = cert.provenance["ham_nn"]
    rounds = info["rounds"]
    row = compare(cert.value_function.values, truth)
    data_seconds = info["collect"]["seconds"] + sum(r.get("augment_seconds", 0) for r in rounds)
    row.update(seconds=seconds, margin=cert.learned.margin, data_seconds=data_seconds,
               first_collection=info["collect"],
               training_seconds=sum(r["h_seconds"] + r.get("u_seconds", 0) for r in rounds),
               solve_seconds=sum(r["solve_seconds"] for r in rounds), rounds=rounds, settings=info["settings"])
    if unshifted and (hs.margin > 0 or hs.calibrated_margin > 0):
        estimator = copy.copy(cert.learned)
        estimator.margin = 0.0
        start = time.perf_counter()
        problem = problem_from_env(env)
        value = solve(cert.value_function.grid, estimator, problem.margin, problem.horizon,
                      run=RunSettings(compile=True, device=DEVICE), progress=True)
        row["unshifted"] = dict(compare(value.values, truth), solve_seconds=time.perf_counter() - start)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, nargs=5, default=[31, 31, 21, 51, 11])
    ap.add_argument("--states", type=int, default=500_000)
    ap.add_argument("--controls", type=int, default=10_000)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--augment-rounds", type=int, default=1)
    ap.add_argument("--calibrated-margin", type=float, default=4.5,
                    help="Ham-NN's shift H_nu - sum_i c_i |p_i|, c = this factor x the per-coordinate bound of 99.9%% "
                         "of H_nu's held-out overestimates (chosen on a 21x21x15x31x9 grid)")
    ap.add_argument("--margin", type=float, default=0.0,
                    help="instead, a uniform shift H_nu - margin |p| (give --calibrated-margin 0)")
    ap.add_argument("--face-fraction", type=float, default=0.3)
    ap.add_argument("--mlp", action="store_true", help="also the paper's MLP H_nu")
    ap.add_argument("--quick", action="store_true")
    add_device(ap)
    args = ap.parse_args()
    global DEVICE
    DEVICE = args.device
    if args.quick:
        args.grid, args.states, args.controls, args.epochs = [11, 11, 7, 13, 5], 20_000, 1000, 5
    torch.set_num_threads(2)
    env = gym.make("safe_gym/Bicycle-v0", envelope="paper")
    grid = tuple(args.grid)
    truth_cert, truth_s = certify(env, "analytic", grid)
    truth = truth_cert.value_function.values
    rows = {}
    ca, ca_s = certify(env, "ham-ca", grid)
    rows["ham-ca"] = dict(compare(ca.value_function.values, truth), seconds=ca_s, solve_seconds=ca_s)
    print("ham-ca", rows["ham-ca"], flush=True)
    fit = FitSettings(epochs=args.epochs, batch_size=1024, patience=20)
    hs = HamNNSettings(n_states=args.states, n_controls=args.controls, fit=fit, augment_rounds=args.augment_rounds,
                       chunk_states=min(10_000, args.states), margin=args.margin,
                       calibrated_margin=args.calibrated_margin, face_fraction=args.face_fraction)
    rows["ham-nn"] = ham_nn_row(env, grid, hs, truth, unshifted=True)
    print("ham-nn", {k: v for k, v in rows["ham-nn"].items() if k != "rounds"}, flush=True)
    if args.mlp:
        mlp = HamNNSettings(n_states=args.states, n_controls=args.controls, architecture="mlp", hidden=(64, 64),
                            fit=fit, augment_rounds=0, chunk_states=min(10_000, args.states), margin=0.0,
                            face_fraction=0.0)
        rows["ham-nn (paper's MLP)"] = ham_nn_row(env, grid, mlp, truth)
    info = machine()
    result = {"machine": info, "command": command(), "grid": args.grid, "ground_truth_seconds": truth_s,
              **rows, "paper": PAPER}
    first = rows["ham-nn"]["first_collection"]
    lines = [
        "## The paper's bicycle table",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
        f"Grid {'x'.join(map(str, args.grid))}, horizon 2 s, WENO3 + RK3, CFL 0.75, compiled float32 solves; "
        f"ground truth = the analytic Hamiltonian on the same solver ({truth_s:.0f} s). "
        f"MSE and FP/FN over all {truth.numel():,} nodes; FP = % of nodes with V > 0 where the truth has V <= 0.",
        "",
        "| method | MSE | FP (%) | FN (%) | max abs error | data (s) | training (s) | solves (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        label = name
        if name == "ham-nn" and args.margin:
            label = f"{name} (margin {args.margin:g})"
        elif name == "ham-nn" and args.calibrated_margin:
            label = f"{name} (calibrated margin x{args.calibrated_margin:g})"
        lines.append(f"| {label} | {r['mse']:.2e} | {r['fp']:.2e} | {r['fn']:.2e} | {r['max_abs']:.2e} | "
                     f"{r.get('data_seconds', 0):.0f} | {r.get('training_seconds', 0):.0f} | "
                     f"{r['solve_seconds']:.0f} |")
        if "unshifted" in r:
            u = r["unshifted"]
            lines.append(f"| {name}, same networks, margin 0 | {u['mse']:.2e} | {u['fp']:.2e} | {u['fn']:.2e} | "
                         f"{u['max_abs']:.2e} | | | {u['solve_seconds']:.0f} |")
    lines += [
        "| Ham-NN, paper (RTX 3090) | 4.45e-04 | 4.1e-04 | | | 300 | 1200 | 2700 |",
        "| Ham-CA, paper | 1e-12 | 0 | | | | | 5400 |",
        "",
        f"Ham-NN: {args.states:,} states x {args.controls:,} controls per state, first collection "
        f"{first['seconds']:.0f} s ({first.get('queries_per_second') or 0:.3g} black-box queries/s, labels polished "
        f"by 8 pattern-search rounds); H_nu = support function of 8 learned velocity vectors, MLP 3x128 on the "
        f"state, {args.epochs} epochs; {args.face_fraction:.0%} of the states drawn near the box's faces; "
        f"{args.augment_rounds} augmentation round(s) of {args.states:,} states at "
        "the solved gradients (x (1 + 0.1 N(0,1))), trained on the union; u_psi 2x64, MAE. "
        + _margin_sentence(args, rows["ham-nn"]["margin"]),
    ]
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write("bicycle_table", result, markdown)


def _margin_sentence(args, margin) -> str:
    if args.margin:
        return (f"Margin: H_nu - {args.margin:g} |p| in every solve, a uniform conservative shift; the margin-0 row "
                "solves the same networks unshifted.")
    if not args.calibrated_margin:
        return "No margin: H_nu as trained."
    weights = ", ".join(f"{c:.2g}" for c in margin)
    return (f"Margin: H_nu - sum_i c_i |p_i| with c = {args.calibrated_margin:g} x the per-coordinate bound that "
            "covers 99.9 % of H_nu's overestimates on the held-out samples, refitted after each training; in the "
            f"last solve c = ({weights}) for ({', '.join(STATE_NAMES)}). The factor was chosen on a 21x21x15x31x9 "
            "grid (x3: 1 false positive, x4: none, x4.5: none); the margin-0 row solves the same networks unshifted.")


if __name__ == "__main__":
    main()
