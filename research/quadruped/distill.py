"""Distil two command-gated experts into one low-level policy (DAgger), for PPO to fine-tune.

    python -m research.quadruped.distill --walker envs/quadruped/data/policy.safetensors \\
        --turner runs/turner.safetensors --base runs/qp_turner/checkpoint.safetensors \\
        --out runs/distilled.safetensors
    python -m research.quadruped.train_policy --init runs/distilled.safetensors --mirror --commands turns ...

Why: on these 2 cores PPO learns one skill at a time. The walker (uniform commands)
walks forward and does not turn; the turner (``--commands in_place --mirror``) turns
in place and does not walk. Switching between two networks by the command trips
the body (2 falls in 20 runs of 20 s with a new random command every second,
none for either network alone), so one network learns both from the pair:

    teacher(obs) = turner(obs) if |r^c| > v^c / 1.5 + 0.1 else walker(obs)

DAgger: the first round of runs is driven by the teacher, the later ones by the
student, all labelled with the teacher's action; the student (the PPO actor's
architecture, seeing the world through the mirror, so r^c >= 0 only) is fitted
by least squares on everything collected so far. Commands are drawn as in
``LocomotionEnv(commands="turns")`` and change every ``command_period`` seconds.
The output is a ``train_policy`` checkpoint: the student as the actor, the critic
and return normaliser of ``--base``, the observation normaliser of the collected
states.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs.quadruped import mirror
from envs.quadruped.locomotion import LocomotionEnv
from envs.quadruped.policy import LowLevelPolicy

__all__ = ["GatedTeacher", "collect", "distill"]


class GatedTeacher:
    """The turner when the command asks mostly for turning, else the walker. ``turn_below``
    (m/s) switches to the other rule: the turner for every command slower than it."""

    def __init__(self, walker: LowLevelPolicy, turner: LowLevelPolicy, turn_below: float | None = None) -> None:
        self.walker, self.turner, self.turn_below = walker, turner, turn_below

    def act(self, obs) -> np.ndarray:
        v, r = obs[-2], obs[-1]
        turning = v < self.turn_below if self.turn_below is not None else abs(r) > v / 1.5 + 0.1
        return self.turner.act(obs) if turning else self.walker.act(obs)


def collect(teacher, driver, steps: int, seed: int, command_period: float = 2.0, mirrored_student: bool = True):
    """``steps`` policy steps of runs in the training env (mirrored for a mirrored student)
    driven by ``driver`` (None: the teacher). Returns the network's observations and the
    teacher's actions as the network must output them (mirrored where the world is), and the falls."""
    env = LocomotionEnv(command_period=command_period, commands="turns", mirror=mirrored_student)
    obs_out, act_out, falls = [], [], 0
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        real = np.concatenate([env.body.proprioception(), env.command])
        label = teacher.act(real)
        mirrored = mirrored_student and env.command[1] < 0
        obs_out.append(obs)
        act_out.append(mirror.action(label) if mirrored else label)
        action = act_out[-1] if driver is None else driver(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            falls += bool(terminated)
            obs, _ = env.reset()  # the env's generator runs on from the seed
    return np.asarray(obs_out, np.float64), np.asarray(act_out, np.float64), falls


def _fit(model, x, y, mean, var, epochs: int, seed: int) -> float:
    """Least squares of the actor's mean action on the teacher's, in the model's normalisation."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(model.policy.mlp_extractor.policy_net, model.policy.action_net)
    params = list(net.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    xs = torch.as_tensor(np.clip((x - mean) / np.sqrt(var + 1e-8), -10, 10), dtype=torch.float32)
    ys = torch.as_tensor(y, dtype=torch.float32)
    n, loss = len(xs), torch.tensor(0.0)
    for _ in range(epochs):
        for idx in torch.randperm(n).split(1024):
            loss = torch.mean((net(xs[idx]) - ys[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        return float(torch.mean((net(xs) - ys) ** 2))


def distill(teacher, base: Path, rounds: int = 4, steps: int = 50_000, epochs: int = 10, seed: int = 0,
            progress: bool = True, mirror: bool = True):
    """The student as an SB3 PPO model (critic from ``base``) and a report per round.
    ``mirror``: the student sees the world through the mirror (r^c >= 0 only)."""
    from research.quadruped.train_policy import actor, load_checkpoint, make_model

    if min(rounds, steps, epochs) < 1:
        raise ValueError(f"rounds, steps and epochs must be >= 1, got {rounds}, {steps}, {epochs}")
    model = make_model(1, seed, "dummy", dict(commands="turns", mirror=mirror))
    load_checkpoint(Path(base), model, {}, weights_only=True)
    xs, ys, report = [], [], []
    for k in tqdm(range(rounds), desc="DAgger", disable=not progress):
        started = time.perf_counter()
        driver = None if k == 0 else actor(model).act
        x, y, falls = collect(teacher, driver, steps, seed=seed * 1000 + k, mirrored_student=mirror)
        xs.append(x)
        ys.append(y)
        x_all, y_all = np.concatenate(xs), np.concatenate(ys)
        norm = model.get_env().obs_rms
        norm.mean, norm.var, norm.count = x_all.mean(0), x_all.var(0), float(len(x_all))
        mse = _fit(model, x_all, y_all, norm.mean, norm.var, epochs, seed + k)
        report.append({"round": k, "driver": "teacher" if k == 0 else "student", "falls": falls,
                       "samples": len(x_all), "mse": mse, "seconds": time.perf_counter() - started})
    return model, report


def main() -> None:
    from research.quadruped.train_policy import save_checkpoint

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--walker", required=True, help="LowLevelPolicy file of the walking expert")
    ap.add_argument("--turner", required=True, help="LowLevelPolicy file of the turning expert")
    ap.add_argument("--base", required=True, help="train_policy checkpoint giving the critic")
    ap.add_argument("--out", required=True, help="the distilled train_policy checkpoint")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=50_000, help="policy steps collected per round")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--turn-below", type=float, help="gate by speed: the turner below this v^c (m/s)")
    ap.add_argument("--no-mirror", action="store_true", help="a student that sees the world as it is")
    args = ap.parse_args()
    torch.set_num_threads(1)
    teacher = GatedTeacher(LowLevelPolicy.load(args.walker), LowLevelPolicy.load(args.turner), args.turn_below)
    model, report = distill(teacher, Path(args.base), args.rounds, args.steps, args.epochs, args.seed,
                            mirror=not args.no_mirror)
    meta = {"distilled": {"walker": args.walker, "turner": args.turner, "base": args.base,
                          "turn_below": args.turn_below, "mirror": not args.no_mirror, "report": report}}
    save_checkpoint(Path(args.out), model, meta)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
