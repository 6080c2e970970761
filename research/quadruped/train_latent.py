"""Collect visited states under the shipped policy and train the autoencoder of x_c.

    python -m research.quadruped.train_latent --visits runs/quadruped_visits \\
        --export envs/quadruped/data/latent.safetensors

The collection (``envs.quadruped.visits``) resumes from ``--visits``; the
autoencoder trains in a minute or two and is written with the range of z it
gives the visited states (the reach box's z bounds are read from it).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from envs.quadruped.body import Body
from envs.quadruped.latent import features, train_autoencoder
from envs.quadruped.policy import LowLevelPolicy
from envs.quadruped.visits import VisitSettings, collect_visits
from envs.quadruped.walker import Walker


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--visits", default="runs/quadruped_visits")
    ap.add_argument("--chunks", type=int, default=40)
    ap.add_argument("--runs-per-chunk", type=int, default=5)
    ap.add_argument("--steps-per-run", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch", type=int, default=512, help="the paper's 10,000 is for its 1M states")
    ap.add_argument("--policy", help="the low-level policy file (default: the shipped one)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--export", required=True)
    args = ap.parse_args()
    torch.set_num_threads(2)
    started = time.perf_counter()
    visits = collect_visits(args.visits, VisitSettings(args.chunks, args.runs_per_chunk, args.steps_per_run, args.seed),
                            workers=args.workers, policy_path=args.policy)
    collected = time.perf_counter() - started
    body, frame = Body(), Walker(LowLevelPolicy.load(args.policy)).frame  # how the policy reads the body
    x = np.stack([features(body, f, frame) for f in visits["full"]])
    x_next = np.stack([[features(body, f, frame) for f in row] for row in visits["next"]])
    started = time.perf_counter()
    model, info = train_autoencoder(x, x_next, epochs=args.epochs, batch=args.batch, seed=args.seed)
    info.update(states=len(x), collect_seconds=collected, train_seconds=time.perf_counter() - started,
                visits=str(args.visits), policy=str(args.policy or "shipped"), frame=frame)
    model.save(args.export, **info)
    print(json.dumps({k: v for k, v in info.items() if k != "loss"}))


if __name__ == "__main__":
    main()
