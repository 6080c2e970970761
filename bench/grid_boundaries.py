"""How much the bicycle's grid value depends on where its box ends.

A grid solver needs values past its box's faces and takes them by extrapolation.
Where the dynamics carry states out through a face (an outflow boundary), the
value near it follows that rule rather than the equations. This benchmark solves
the paper's problem (analytic H, horizon 2 s, "paper" envelope) on the paper's
box and on boxes widened along one axis with nodes at the same spacing, and
compares the values at the paper box's nodes: a widening that moves them is one
the paper box's truth depends on. Positions run on 16 nodes (spacing 2/3 m, half
the paper's resolution) to keep each solve to about three minutes here.

    python bench/grid_boundaries.py                 # 5 to 7 minutes here
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from _report import add_device, command, machine, write

import safe_gym
from safe_gym.problem import problem_from_env

AXES = ("p_x", "p_y", "v", "heading", "steering")


DEVICE = "cpu"  # --device: where the solves run


def solve(env, low, high, shape) -> tuple[torch.Tensor, float]:
    t0 = time.perf_counter()
    cert = safe_gym.compute_certificate(env, "analytic", safe_gym.GridSolver(tuple(shape)), progress=False,
                                        device=DEVICE, state_low=low, state_high=high)
    return cert.value_function.values.double().cpu(), time.perf_counter() - t0


def widened(problem, base_shape, axis: int, extra: int, both_positions: bool = False):
    """The box and shape with ``extra`` nodes added on each side of ``axis`` (and of p_y with p_x)."""
    low, high, shape = list(problem.state_box.low), list(problem.state_box.high), list(base_shape)
    for a in ((0, 1) if both_positions else (axis,)):
        spacing = (high[a] - low[a]) / (shape[a] - 1)
        low[a] -= extra * spacing
        high[a] += extra * spacing
        shape[a] += 2 * extra
    return low, high, shape


def inner(values, axis: int, extra: int, both_positions: bool = False) -> torch.Tensor:
    index = [slice(None)] * values.dim()
    for a in ((0, 1) if both_positions else (axis,)):
        index[a] = slice(extra, values.shape[a] - extra)
    return values[tuple(index)]


def compare(base, other, axis: int, speeds: torch.Tensor) -> dict:
    """Differences at the base grid's nodes; ``speeds``: its speed coordinates."""
    err = (base - other) ** 2
    faces = torch.cat([err.select(axis, 0).reshape(-1), err.select(axis, -1).reshape(-1)])
    fast = err[:, :, speeds >= 3.0 - 1e-9]
    return {"mse": float(err.mean()), "max_abs": float((base - other).abs().max()),
            "mse_on_faces": float(faces.mean()), "mse_fast": float(fast.mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, nargs=5, default=[16, 16, 21, 51, 11])
    ap.add_argument("--threads", type=int, default=2)
    add_device(ap)
    args = ap.parse_args()
    global DEVICE
    DEVICE = args.device
    torch.set_num_threads(args.threads)
    env = gym.make("safe_gym/Bicycle-v0", envelope="paper")
    problem = problem_from_env(env)
    if min(args.grid) < 2:
        raise ValueError(f"--grid needs at least 2 nodes per axis, got {args.grid}")
    base, base_s = solve(env, problem.state_box.low, problem.state_box.high, args.grid)
    speeds = torch.linspace(problem.state_box.low[2], problem.state_box.high[2], args.grid[2], dtype=torch.float64)
    # (axis, nodes added per side, both positions); steering twice: out to pi/3 (the
    # envelope's lock) and past it, to see whether pi/3 is far enough
    cases = [(0, (args.grid[0] - 1) // 2, True), (2, 4, False), (4, 5, False), (4, 7, False)]
    rows, solved = {}, []
    for axis, extra, both in cases:
        low, high, shape = widened(problem, args.grid, axis, extra, both)
        values, seconds = solve(env, low, high, shape)
        solved.append(inner(values, axis, extra, both))
        name = f"{'positions' if both else AXES[axis]} to [{low[axis]:.2f}, {high[axis]:.2f}]"
        rows[name] = dict(compare(base, solved[-1], axis, speeds), seconds=seconds, shape=shape)
        print(name, rows[name], flush=True)
    rows["the last two against each other"] = compare(solved[2], solved[3], 4, speeds)
    info = machine()
    result = {"machine": info, "command": command(), "grid": args.grid, "base_seconds": base_s, "rows": rows}
    lines = [
        "## The bicycle's grid value and its box (outflow faces)",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
        f"The paper's problem (analytic H, horizon 2 s) on {'x'.join(map(str, args.grid))} over the paper's box "
        f"({base_s:.0f} s), against the same problem on a box widened along one axis with nodes at the same "
        "spacing, compared at the paper box's nodes. Faces: the nodes on the widened axis's two faces of the "
        "paper box (p_x's for the positions row); fast: v >= 3 m/s.",
        "",
        "| widened | MSE | max abs | MSE on the faces | MSE, fast | solve (s) |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['mse']:.1e} | {r['max_abs']:.3f} | {r['mse_on_faces']:.1e} | "
                     f"{r['mse_fast']:.1e} | {r['seconds']:.0f} |" if "seconds" in r else
                     f"| {name} | {r['mse']:.1e} | {r['max_abs']:.3f} | {r['mse_on_faces']:.1e} | "
                     f"{r['mse_fast']:.1e} | |")
    lines += ["", "`bench/deepreach_bicycle.py --steering-lock L` solves its truth on a steering axis widened "
              "to +-L this way."]
    markdown = "\n".join(lines)
    print(markdown)
    write("grid_boundaries", result, markdown)


if __name__ == "__main__":
    main()
