"""How often the low-level policy falls from the verification's drawn states.

The quadruped's verification (bench/quadruped.py) starts its rollouts from states
drawn uniformly in the reach box, the legs drawn as the paper's draw does
(``envs.quadruped.lift``). A fall there is a violation whatever V, and at
eps = 1e-3 with 40,000 samples (6 violations allowed at beta = 1e-10) a policy
that falls from more than about 1 in 7,000 of them sets delta by its falls alone.
This measures that rate for each policy: per draw, x_c uniform in the env's box
with the position moved 5 m from the obstacle (so that only falls end a run), a
command uniform in the command box, ``reset(options={"state": x})`` and the
env's horizon (10 steps of 0.1 s) of that command; a run falls when
``info["fell"]``.

    python bench/quadruped_falls.py                     # the shipped travel policy and the walker, 2,000 draws
    python bench/quadruped_falls.py --policy P --encoder E --draws 1000
    python bench/quadruped_falls.py --quick
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from _report import command, machine, write
from tqdm import tqdm

from envs.quadruped.env import HORIZON, QuadrupedEnv
from envs.quadruped.latent import LATENT_FILE, TRAVEL_LATENT_FILE
from envs.quadruped.locomotion import COMMAND_HIGH, COMMAND_LOW
from envs.quadruped.policy import POLICY_FILE, TRAVEL_POLICY_FILE

AWAY = 5.0  # metres from the obstacle: no run reaches it within the horizon
ROOT = Path(__file__).resolve().parents[1]


def _name(path) -> str:
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def falls(policy, encoder, draws: int, seed: int, progress: bool = True) -> dict:
    env = QuadrupedEnv(policy=policy, encoder=encoder)
    rng = np.random.default_rng(seed)
    low, high = np.array(env.state_low), np.array(env.state_high)
    steps = round(HORIZON / env.dt)
    fell, started = 0, time.perf_counter()
    for i in tqdm(range(draws), disable=not progress, desc="draws", unit="draw"):
        x = rng.uniform(low, high)
        x[:2] += AWAY
        u = rng.uniform(COMMAND_LOW, COMMAND_HIGH)
        env.reset(seed=i, options={"state": x})
        for _ in range(steps):
            _, _, terminated, _, info = env.step(u)
            if terminated:
                fell += bool(info["fell"])
                break
    return {"policy": _name(policy), "encoder": _name(encoder), "draws": draws, "falls": fell, "rate": fell / draws,
            "steps": steps, "seconds": time.perf_counter() - started}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", help="a policy file (default: the shipped travel policy and the walker)")
    ap.add_argument("--encoder", help="its autoencoder file; give both or neither")
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if (args.policy is None) != (args.encoder is None):
        ap.error("--policy and --encoder go together")
    if args.draws < 1:
        ap.error(f"--draws must be at least 1, got {args.draws}")
    torch.set_num_threads(1)
    pairs = ([(args.policy, args.encoder)] if args.policy else
             [(TRAVEL_POLICY_FILE, TRAVEL_LATENT_FILE), (POLICY_FILE, LATENT_FILE)])
    draws = 20 if args.quick else args.draws
    rows = [falls(p, e, draws, args.seed) for p, e in pairs]
    info = machine()
    lines = ["## The quadruped's falls from the verification's drawn states", "",
             f"`{command()}` on {info['cpu']}, {info['cores']} cores, {info['date']}. Per draw: x_c uniform in the "
             f"env's box, {AWAY:g} m from the obstacle, a command uniform in the command box, held for the horizon "
             f"({rows[0]['steps']} steps of 0.1 s) from `reset(options={{\"state\": x}})`. At eps = 1e-3, 40,000 "
             "verification samples allow 6 violations (beta = 1e-10): a fall rate above about 1.5e-4 sets delta.", "",
             "| policy | draws | falls | rate | seconds |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['policy']}` | {r['draws']:,} | {r['falls']} | {r['rate']:.2e} | {r['seconds']:.0f} |")
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        # one policy's run gets its own section, so that it does not replace the shipped pair's
        section = "quadruped_falls" + (f"_{Path(args.policy).stem}" if args.policy else "")
        write(section, {"machine": info, "command": command(), "rows": rows}, markdown)


if __name__ == "__main__":
    main()
