"""What sets the bicycle's verified delta: the grid or the control period?

    python bench/delta_grid.py     # three grids at the env's 50 ms, the first also at 25 ms
    python bench/delta_grid.py --grids 21x21x11x21x7 --shorter-dt

For each grid at the env's control period, and the first grid at the shorter periods:
``compute_certificate`` on its defaults (Ham-CA, the grid
solver, verified with 30,000 rollouts that hold the certificate's action for one control
period, as the filter holds it) and the delta(1e-3) it arrives with, and its seconds.
"""

from __future__ import annotations

import argparse
import time

import _report


def one(grid: tuple[int, ...], control_dt: float) -> dict:
    import gymnasium as gym

    import safe_gym

    env = gym.make("safe_gym/Bicycle-v0", control_dt=control_dt)
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver(grid), progress=False)
    nodes = 1
    for n in grid:
        nodes *= n
    return dict(grid="x".join(map(str, grid)), nodes=nodes, control_dt=control_dt, delta=float(cert.threshold),
                epsilon=cert.epsilon, seconds=time.perf_counter() - start)


def markdown(rows: list[dict], meta: dict) -> str:
    lines = ["## The bicycle's delta against grid and control period", "",
             f"`{meta['command']}` ({meta['machine']['cpu']}, {meta['machine']['torch_threads']} threads): "
             "`compute_certificate` on its defaults, delta at epsilon = 1e-3.", "",
             "| grid | nodes | control period [s] | delta(1e-3) | seconds |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['grid']} | {r['nodes']:,} | {r['control_dt']:g} | {r['delta']:.3f} | {r['seconds']:.0f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", nargs="+", default=["21x21x11x21x7", "25x25x11x25x7", "31x31x15x31x9"])
    ap.add_argument("--shorter-dt", nargs="*", type=float, default=[0.025],
                    help="control periods [s] for the first grid besides the env's 0.05")
    args = ap.parse_args()
    grids = [tuple(int(n) for n in g.split("x")) for g in args.grids]
    rows = [one(g, 0.05) for g in grids] + [one(grids[0], dt) for dt in args.shorter_dt]
    meta = dict(command=_report.command(), machine=_report.machine())
    _report.write("delta_grid", dict(meta, rows=rows), markdown(rows, meta))
    print(markdown(rows, meta))


if __name__ == "__main__":
    main()
