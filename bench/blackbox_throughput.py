"""Algorithm-1 label throughput on the bicycle: black-box queries per second.

For B states and K controls each, query the black box at every (state,
control) pair through ``EnvBlackBox`` and keep max_k <p, f^(x, u_k)>, as the
dataset labelling of Algorithm 1 does. Every pair is a full call of the
simulator: the kernel does not know the system is a bicycle. Controls are
drawn uniformly, fresh for every block of states (the timing includes drawing
them). The paper reports 5e9 queries in about 5 minutes on an RTX 3090
(1.7e7 queries/s); our target on 2 CPU cores is 4e7 queries/s.

    python bench/blackbox_throughput.py            # full run (a few minutes)
    python bench/blackbox_throughput.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from _report import command, machine, write

import safe_gym
from reach.hamiltonian import ProjectedFlowMax

PAPER_RATE = 5e9 / 300  # queries/s, RTX 3090
TARGET_RATE = 4e7


def run(kernel: ProjectedFlowMax, x, p, n_controls: int, block: int, dtype, seed: int) -> float:
    """Label all states; controls drawn per block of states. Returns seconds.

    n_controls = 1 is the "distinct pairs" layout: one control per state, drawn
    for each state, so no two queries share a state.
    """
    gen = torch.Generator().manual_seed(seed)
    lo, hi = kernel.problem.control_box.tensors(dtype=dtype)
    start = time.perf_counter()
    for i in range(0, x.shape[0], block):
        shape = (min(block, x.shape[0] - i), 1, lo.shape[0]) if n_controls == 1 else (n_controls, lo.shape[0])
        u = lo + (hi - lo) * torch.rand(*shape, generator=gen, dtype=dtype)
        kernel(x[i:i + block], p[i:i + block], u)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--states", type=int, default=4000, help="B, states per configuration")
    ap.add_argument("--controls", type=int, default=10_000, help="K, controls per state (the paper: 10k)")
    ap.add_argument("--block", type=int, default=16, help="states sharing one draw of K controls")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes; best and median reported")
    ap.add_argument("--quick", action="store_true", help="small sizes, eager only")
    args = ap.parse_args()
    if args.quick:
        args.states, args.controls = 64, 1000
    env = gym.make("safe_gym/Bicycle-v0")
    box = safe_gym.EnvBlackBox(env)
    problem = safe_gym.problem_from_env(env)
    gen = torch.Generator().manual_seed(0)
    rows = []
    queries = args.states * args.controls
    layouts = {"states x controls": (args.states, args.controls, args.block),
               "distinct pairs": (queries, 1, args.block * args.controls)}
    configs = [(lay, dt, c) for lay in layouts for c in ((False,) if args.quick else (False, True))
               for dt in (torch.float32, torch.float64)]
    for layout, dtype, compiled in configs:
        states, controls, block = layouts[layout]
        x = problem.state_box.sample(states, generator=gen, dtype=dtype)
        g = 2 * torch.rand(states, problem.state_dim, generator=gen, dtype=dtype) - 1
        p = g / g.norm(dim=1, keepdim=True)
        kernel = ProjectedFlowMax(box, problem, chunk_size=block * controls, compile=compiled, query_dtype=dtype)
        start = time.perf_counter()
        run(kernel, x[:block], p[:block], controls, block, dtype, seed=1)  # compiles
        warm = time.perf_counter() - start
        times = sorted(run(kernel, x, p, controls, block, dtype, seed=2 + r) for r in range(args.repeats))
        rate, median = queries / times[0], queries / times[len(times) // 2]
        rows.append({"layout": layout, "dtype": str(dtype).removeprefix("torch."), "compiled": kernel.compiled,
                     "queries": queries, "seconds_best": round(times[0], 3),
                     "queries_per_s": rate, "queries_per_s_median": median,
                     "vs_paper": rate / PAPER_RATE, "vs_target": rate / TARGET_RATE, "warmup_s": round(warm, 1)})
        print(rows[-1], flush=True)
    info = machine()
    data = {"machine": info, "command": command(), "states": args.states, "controls": args.controls,
            "block": args.block, "paper_rate": PAPER_RATE, "target_rate": TARGET_RATE, "rows": rows}
    lines = [
        "## Black-box label throughput (bicycle, Algorithm 1)",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}.",
        f"*states x controls* (Algorithm 1): {args.states} states x {args.controls} uniform controls, fresh per "
        f"block of {args.block} states. *distinct pairs*: {queries} states, one control each, so no two queries "
        "share a state (the compiler can then not reuse a state's trigonometry across its controls). Every pair "
        "is one `EnvBlackBox.step` query; label max_k <p, flow>. "
        f"Paper: {PAPER_RATE:.2g} queries/s (RTX 3090); target: {TARGET_RATE:.0e}/s. "
        f"Best and median of {args.repeats} passes; warm-up = the first (compiling) call.",
        "",
        "| layout | dtype | compiled | queries/s (best) | queries/s (median) | x paper | x target | warm-up s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {r['layout']} | {r['dtype']} | {r['compiled']} | {r['queries_per_s']:.3g} | "
              f"{r['queries_per_s_median']:.3g} | {r['vs_paper']:.2f} | {r['vs_target']:.2f} | {r['warmup_s']} |"
              for r in rows]
    if not args.quick:
        write("blackbox_throughput", data, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
