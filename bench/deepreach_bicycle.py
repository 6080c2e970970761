"""DeepReach against the grid where the truth is known: the bicycle, analytic H.

The ground truth is our grid solver's value on the paper's grid (31, 31, 21,
51, 11), horizon 2 s, analytic Hamiltonian (the bicycle's "paper" envelope).
DeepReach trains on the same problem with the same analytic Hamiltonian; we
compare V(x, 0) at every grid node: MSE, max error, and the sign agreement
(the share of nodes both call safe or both call unsafe).

One subtlety decides the comparison: at 5 m/s a trajectory leaves the 10 m box
within 2 s, and the value at a state depends on where its trajectories go.
The grid supplies that with its boundary rule (values extrapolated past the
faces); a network trained on the box alone is not constrained outside it, so
near outflow faces many values satisfy the residual equally well. Each row of
``--train-half-widths`` trains DeepReach on positions in [-w, w]^2 (the other
coordinates on the paper's box) and is compared on the paper's nodes: w = 5
is the paper's box, w = 15 holds the 10 m a car covers in 2 s at 5 m/s.

The steering axis has the same outflow: at |delta| = pi/6 (the box's face) a
control of 2 rad/s turns the wheel past the face, and the grid's value near it
follows its extrapolation rule, not the equations (``bench/grid_boundaries.py``,
on 16 x 16 positions: widening the steering axis to the "paper" envelope's lock
pi/3 moves the value at the paper's nodes by MSE 3e-3, 9e-3 on the faces, 6e-3
above 3 m/s; on to 72 degrees by 4e-5 more; widening the speed axis or the
positions moves it by 6e-6 or less). ``--steering-lock`` widens both: the truth is
solved on steering nodes at the paper's spacing out to the lock and read at the
paper's nodes, and DeepReach trains on steering in [-lock, lock]. The paper-box
grid is compared too (``vs_paper_box_grid``).

    python bench/deepreach_bicycle.py                 # two rows, ~35 min here
    python bench/deepreach_bicycle.py --quick         # a smoke run
    python bench/deepreach_bicycle.py --steering-lock 1.0472 ...   # truth and training to pi/3
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import torch
from _report import add_device, command, machine, write
from grid_boundaries import inner, solve, widened

import safe_gym
from reach.blackbox import flow
from reach.deepreach import DeepReachSettings, train_value
from reach.deepreach.train import OBJECTIVES
from safe_gym.problem import problem_from_env, reference_hamiltonian


def compare(value, grid, values) -> dict:
    """V(x, 0) against ``values`` at the nodes of ``grid``."""
    v = value.value(grid.states(dtype=torch.float64), 0.0).double().cpu()
    g = values.double().reshape(-1)
    err = v - g
    row = {"mse": float((err ** 2).mean()), "max_abs": float(err.abs().max()),
           "sign_agreement": float(((v > 0) == (g > 0)).double().mean()),
           "fp": 100 * float(((v > 0) & (g <= 0)).double().mean()),
           "fn": 100 * float(((v <= 0) & (g > 0)).double().mean())}
    # where the error lives: the MSE at each speed node
    per_speed = (err ** 2).reshape(grid.shape).mean(dim=(0, 1, 3, 4)).tolist()
    row["mse_by_speed"] = {f"{s:.2f}": m for s, m in zip(grid.coordinates[2].tolist(), per_speed)}
    return row


STEER = 4  # the steering axis


def steering_nodes(problem, shape, lock: float | None) -> tuple[float, int]:
    """The steering lock rounded to the paper grid's spacing, and the nodes added on each side."""
    lo, hi = problem.state_box.low[STEER], problem.state_box.high[STEER]
    if lock is None:
        return hi, 0
    if shape[STEER] < 2:
        raise ValueError(f"--steering-lock needs at least 2 steering nodes, got {shape[STEER]}")
    spacing = (hi - lo) / (shape[STEER] - 1)
    extra = round((lock - hi) / spacing) if math.isfinite(lock) else 0
    rounded = hi + extra * spacing
    # tan(delta) grows without bound at pi/2: the grid's time step would shrink to nothing
    if not (math.isfinite(lock) and lock >= hi and rounded < math.pi / 2 - 1e-6):
        raise ValueError(f"--steering-lock must be in [{hi:.4f}, pi/2) after rounding to the grid's "
                         f"spacing {spacing:.4f}, got {lock}")
    return rounded, extra


def wide_steering_truth(env, problem, shape, lock: float, extra: int):
    """The grid's value with steering nodes out to +-lock, read at the paper box's nodes."""
    low, high, wide = widened(problem, shape, STEER, extra)
    values, seconds = solve(env, low, high, wide)
    return inner(values, STEER, extra).contiguous(), seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, nargs=5, default=[31, 31, 21, 51, 11])
    ap.add_argument("--train-half-widths", type=float, nargs="+", default=[5.0, 15.0])
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--iterations", type=int, default=10_000)
    ap.add_argument("--pretrain", type=int, default=500)
    ap.add_argument("--counter-end", type=int, default=7000)
    ap.add_argument("--steering-lock", type=float, default=None,
                    help="solve the truth and train on steering in [-lock, lock] (rad; default: the paper's pi/6)")
    ap.add_argument("--focus-half-width", type=float, default=None,
                    help="draw --focus-fraction of each iteration's states with positions in [-w, w]^2")
    ap.add_argument("--focus-fraction", type=float, default=0.75)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--decay", type=float, default=0.9998)
    ap.add_argument("--threads", type=int, default=2)
    add_device(ap)
    ap.add_argument("--work-dir", default=None,
                    help="checkpoint each row's training here (an interrupted run resumes) and save its value")
    ap.add_argument("--objectives", nargs="+", choices=OBJECTIVES, default=["hjb"],
                    help="what the network is fitted to: DeepReach's HJB residual, or the paper's FVI / D-FVI "
                         "baselines (the Bellman target of the black box's 2 ms step over the 2x2 control corners); "
                         "other than hjb alone, the page is deepreach_bicycle_objectives")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.grid, args.iterations, args.pretrain, args.counter_end = [11, 11, 7, 13, 5], 300, 50, 200
    torch.set_num_threads(args.threads)
    env = gym.make("safe_gym/Bicycle-v0", envelope="paper")
    problem = problem_from_env(env)
    lock, extra = steering_nodes(problem, args.grid, args.steering_lock)
    t0 = time.perf_counter()
    paper_box = safe_gym.compute_certificate(env, "analytic", safe_gym.GridSolver(tuple(args.grid)),
                                             progress=False).value_function
    truths = {"paper_box": (paper_box.values, time.perf_counter() - t0)}
    if extra:
        truths["wide_steering"] = wide_steering_truth(env, problem, args.grid, lock, extra)
    truth_key = "wide_steering" if extra else "paper_box"
    truth, truth_s = truths[truth_key]
    grid = paper_box.grid
    settings = DeepReachSettings(width=args.width, hidden_layers=args.layers, numpoints=args.points,
                                 pretrain_iters=args.pretrain, counter_end=args.counter_end,
                                 iterations=args.iterations, lr=args.lr, lr_decay=args.decay,
                                 value_scale=float(problem.margin(torch.tensor([[5.0, 5.0, 0, 0, 0]]))) / 0.02)
    box = safe_gym.EnvBlackBox(env)

    def flows(x, u):  # the black box's flows, for FVI and D-FVI's one-step targets
        return flow(box, problem, x.double(), u.double()).to(x.dtype)

    rows = {}
    for w in args.train_half_widths:
        low, high = list(problem.state_box.low), list(problem.state_box.high)
        low[:2], high[:2] = [-w, -w], [w, w]
        low[STEER], high[STEER] = -lock, lock
        wide = problem_from_env(env, state_low=low, state_high=high)
        fw = args.focus_half_width
        if fw is not None and fw < w:
            flo, fhi = list(low), list(high)
            flo[:2], fhi[:2] = [-fw, -fw], [fw, fw]
            settings = replace(settings, focus_low=tuple(flo), focus_high=tuple(fhi),
                               focus_fraction=args.focus_fraction)
        else:
            settings = replace(settings, focus_low=None, focus_high=None)
        ckpt = None
        if args.work_dir is not None:
            Path(args.work_dir).mkdir(parents=True, exist_ok=True)
            ckpt = Path(args.work_dir) / (f"w{w:g}.ckpt" if not extra else f"w{w:g}_steer{lock:.3f}.ckpt")
        for objective in args.objectives:
            chosen = replace(settings, objective=objective, bellman_nodes=2)
            at = None if ckpt is None or objective == "hjb" else ckpt.with_name(f"{ckpt.stem}_{objective}.ckpt")
            value = train_value(wide, reference_hamiltonian(env, wide), chosen, device=args.device,
                                checkpoint=ckpt if objective == "hjb" else at, flows=flows)
            if ckpt is not None:
                value.save((ckpt if objective == "hjb" else at).with_suffix(".safetensors"))
            # the training's own clock (it adds up across resumes)
            row = dict(compare(value, grid, truth), train_seconds=value.info["seconds"],
                       final_loss=value.info["losses"][-1][1], focus_half_width=fw if settings.focus_low else None)
            row["seconds_per_iteration"] = row["train_seconds"] / args.iterations
            if extra:
                row["vs_paper_box_grid"] = compare(value, grid, paper_box.values)
            key = f"{w:g}" if args.objectives == ["hjb"] else f"{w:g} {objective}"
            rows[key] = row
            print(key, row, flush=True)
    info = machine()
    g = truth
    result = {"machine": info, "command": command(), "grid": args.grid, "truth_seconds": truth_s,
              "truth": truth_key, "steering_lock": lock, "truth_seconds_paper_box": truths["paper_box"][1],
              "settings": settings.__dict__, "device": args.device, "rows": rows, "target_mse": 1e-3}
    lines = [
        "## DeepReach against the grid (bicycle, analytic H)",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}, "
        f"device {args.device}. Truth: our grid solver on {'x'.join(map(str, args.grid))}, horizon 2 s "
        f"({truths['paper_box'][1]:.0f} s)"
        + (f"; and with the steering axis widened to +-{lock:.4f} rad ({args.grid[STEER] + 2 * extra} nodes at "
           f"the paper's spacing, {truth_s:.0f} s), read at the paper's nodes: the truth of the first columns "
           "(the paper box's faces are outflow boundaries, see the script's docstring); DeepReach trains on the "
           "same steering range" if extra else "")
        + f". DeepReach: SIREN {args.layers}x{args.width}, {args.points:,} points per iteration, "
        f"{args.iterations:,} iterations ({args.pretrain:,} at tau = 0, curriculum over {args.counter_end:,}), "
        f"Adam {args.lr:g} decayed x{args.decay} per iteration, c = {settings.value_scale:.0f}"
        + (f"; {100 * args.focus_fraction:g} % of each iteration's states drawn with positions in "
           f"[-{args.focus_half_width:g}, {args.focus_half_width:g}]^2, the rest in the whole training box "
           "(rows whose box is wider than that). "
           if args.focus_half_width is not None else ". ") +
        f"Compared at all {g.numel():,} nodes of the paper's box, t = 0.",
        "",
        "| trained on positions (objective) | MSE | max abs error | sign agreement | FP (%) | FN (%) | training (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for w, r in rows.items():
        lines.append(f"| {_label(w)} | {r['mse']:.2e} | {r['max_abs']:.3f} | {100 * r['sign_agreement']:.2f} % | "
                     f"{r['fp']:.2f} | {r['fn']:.2f} | {r['train_seconds']:.0f} |")
    if extra:
        lines += ["", "The same networks against the paper-box grid (its steering faces extrapolated):", "",
                  "| trained on positions | MSE | max abs error | sign agreement | FP (%) | FN (%) |",
                  "|---|---|---|---|---|---|"]
        for w, r in rows.items():
            q = r["vs_paper_box_grid"]
            lines.append(f"| {_label(w)} | {q['mse']:.2e} | {q['max_abs']:.3f} | "
                         f"{100 * q['sign_agreement']:.2f} % | {q['fp']:.2f} | {q['fn']:.2f} |")
    for w, r in rows.items():
        lines += ["", f"MSE by speed, {_label(w)} (m/s: MSE): "
                  + ", ".join(f"{k}: {m:.1e}" for k, m in r["mse_by_speed"].items()) + "."]
    lines += ["", "Target (issue 6): MSE <= 1e-3."]
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write("deepreach_bicycle" if args.objectives == ["hjb"] else "deepreach_bicycle_objectives", result, markdown)


def _label(key: str) -> str:
    """A row's key, "15" or "15 fvi", as the box it trained on (and its objective)."""
    w, *objective = key.split()
    return f"[-{w}, {w}]^2" + (f" ({objective[0]})" if objective else "")


if __name__ == "__main__":
    main()
