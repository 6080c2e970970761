"""Table I's car row on this machine: Ham-NN and Ham-CA with DeepReach, verified.

For each method: DeepReach on the slip-wheel car (6-D, horizon 1.5 s) with the
method's Hamiltonian estimator, then conformal verification (``safe-gym
verify``): N uniform states of the box, the certificate's safe policy rolled out
through the black box for the horizon (each safe action held for the env's
control period, 0.05 s, as the filter deploys it), and the verified BRT volume
mu_eps = % of the box outside S = {V > delta} at eps = 1e-2 and 1e-3, beta =
1e-10, with the paper code's joint rule (the one that reproduces Table I; the
conditional rule's figures are written beside it).

What limits Ham-NN's mu at eps = 1e-3 is its policy, u_psi. Of the 1,000 failed
rollouts with the highest V (a 20k-iteration certificate), 97.7 % still fail when
u_psi is recomputed every millisecond and 95 % under the paper's 2.5 ms
re-evaluation at the time-to-go (``--hold paper``), but only 27 % (paper hold) to
34 % (held 0.05 s) when the policy is the argmax of <grad V, f^> over 400 controls
queried through the black box.
The failures are high-speed runs straight at the obstacle, where swerving left
and right tie: a regression averages them. ``--control-data gradients
--control-grid 15`` trains u_psi where the policy asks it (at the value's
gradients) as a classifier over a 15 x 15 control grid.

With that policy, what limits mu at 1e-3 is the value near the lateral-speed
faces: of the 300 highest-V failures of a 20k-iteration certificate re-rolled
with the black-box argmax, all that failed again had slid past U_y = +-2 m/s
first (of random failures, 14 %),
where an unwidened network is never trained. ``--widen 0 0 0 0 2 0.5`` trains
DeepReach, and Ham-NN's data, on U_y in [-4, 4] and r in [-2.5, 2.5] (half of
each iteration's states in the paper's box; the default) and verifies on the
paper's box.

``--policies learned grid`` verifies each certificate twice: with its own policy
(u_psi; Ham-CA's corners) and with the black-box argmax over the same 15 x 15
grid u_psi classifies into (``Certificate.with_policy("grid")``), which has no
classification error and costs 225 black-box queries per decision.

The paper's sizes (SIREN 3x256, 10k points, 100k+ iterations; 1M states x 10k
controls) are GPU sizes; the defaults here are what two CPU cores afford in
about an hour, stated in the output. ``--work-dir`` keeps the data, checkpoints
and certificates: a rerun resumes a cut training or reuses a finished one (and
refuses one trained with other settings).

    python bench/car_table.py                      # both methods, the defaults below
    python bench/car_table.py --quick              # a smoke run
    python bench/car_table.py --methods ham-nn --policies learned grid --work-dir runs/car
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import torch
from _report import add_device, command, machine, write

import safe_gym
from reach.deepreach import DeepReachSettings
from reach.ham_nn import HamNNSettings
from reach.training import FitSettings
from reach.verify import RULES, select_delta
from safe_gym.verification import VerifySettings, rollout_samples

PAPER = {"ham-nn": {"mu_1e-2": 3.48, "mu_1e-3": 4.33, "hours": 1.5},
         "ham-ca": {"mu_1e-2": 3.91, "mu_1e-3": 10.30, "hours": 0.5}}
EPSILONS = (1e-2, 1e-3)
CONTROL_TEXT = {False: "regressing the maximising control (the paper's)",
                True: "classifying the maximiser over a {n} x {n} control grid"}
DATA_TEXT = {"dataset": "H_nu's data", "gradients": "new samples at the solved value's gradients"}
GRID_TEXT = (" Grid policy: the same value function, the safe action the argmax of <grad V, f^> over the {n} x {n} "
             "control grid (corners included), every node queried through the black box "
             "(`Certificate.with_policy('grid', nodes={n})`; u_psi is trained to pick from the same grid).")
WIDEN_TEXT = (", trained on the box widened by {w} past each face ({f:g} % of each iteration's states in the "
              "paper's box; Ham-NN's data on the widened box), verified on the paper's box")
HOLD_TEXT = {"control_period": "safe action held 0.05 s from V at t = 0, as the filter deploys it (the paper: "
                               "re-evaluated every 2.5 ms at the time-to-go)",
             "step": "safe action recomputed every 1 ms black-box step from V at t = 0",
             "paper": "safe action re-evaluated every 2 ms (2.5 ms, the paper's, rounded to the 1 ms black box) "
                      "from V at the rollout's time-to-go, as the paper's verification"}


def certify(env, method, dr: DeepReachSettings, hs: HamNNSettings, work: str,
            device: str = "cpu") -> tuple[safe_gym.Certificate, float]:
    """The method's certificate and its training seconds; a certificate saved in ``work`` by an
    earlier run with the same settings is loaded, a training cut short resumes."""
    saved = Path(work) / f"{method}.cert"
    saved.parent.mkdir(parents=True, exist_ok=True)
    settings = {"deepreach": dr.__dict__, "ham_nn": hs.to_json() if method == "ham-nn" else None}
    if (saved / "manifest.json").exists():
        cert = safe_gym.Certificate.load(saved)
        if cert.provenance.get("car_table") == json.loads(json.dumps(settings)):
            return cert, cert.provenance["car_table_seconds"]
        raise SystemExit(f"{saved} was trained with other settings; give another --work-dir")
    start = time.perf_counter()
    extra = {"ham_nn": hs, "work_dir": f"{work}/{method}"} if method == "ham-nn" else {
        "checkpoint": f"{work}/{method}.ckpt"}
    cert = safe_gym.compute_certificate(env, method, safe_gym.DeepReachSolver(dr), device=device, **extra)
    cert.provenance["car_table"], cert.provenance["car_table_seconds"] = settings, time.perf_counter() - start
    cert.save(saved)
    return cert, cert.provenance["car_table_seconds"]


def run(env, method, dr: DeepReachSettings, hs: HamNNSettings, samples: list[int], work: str,
        hold: str, policies: list[str], nodes: int, device: str = "cpu") -> dict[str, dict]:
    """{row name: row}: the method's certificate, verified with each of ``policies``
    ("learned": its own estimator's argmax; "grid": the black-box argmax over ``nodes``
    per control axis, ``Certificate.with_policy``)."""
    cert, wall = certify(env, method, dr, hs, work, device)
    # Training = the sum of the parts' own clocks, which run on across resumed runs (DeepReach's, the
    # fits', the collections'), so a certificate finished from an earlier run's checkpoints is counted
    # whole; wall_seconds is the invocation's that made it.
    row = {"wall_seconds": wall, "deepreach_seconds": cert.value_function.info["seconds"],
           "final_loss": cert.value_function.info["losses"][-1][1]}
    row["training_seconds"] = row["deepreach_seconds"]
    if method == "ham-nn":
        info = cert.provenance["ham_nn"]
        row["data_seconds"] = info["collect"]["seconds"] + sum(r.get("augment_seconds", 0) for r in info["rounds"])
        row["h_seconds"] = sum(r["h_seconds"] + r.get("u_seconds", 0) for r in info["rounds"])
        row["h_val_loss"] = info["rounds"][-1]["h_net"]["best_val_loss"]
        if "control" in info:
            row["data_seconds"] += info["control"]["collect_seconds"]
            row["h_seconds"] += info["control"]["u_seconds"]
        earlier_solves = sum(r["solve_seconds"] for r in info["rounds"][:-1])  # augmentation rounds' values
        row["training_seconds"] += row["data_seconds"] + row["h_seconds"] + earlier_solves
    rows = {}
    for policy in policies:
        name = method if policy == "learned" else f"{method}, {nodes} x {nodes} grid policy"
        deployed = cert if policy == "learned" else cert.with_policy("grid", nodes=nodes)
        rows[name] = {**row, "policy": policy, **verify(deployed, env, samples, hold)}
        print(name, rows[name], flush=True)
    return rows


def verify(cert, env, samples: list[int], hold: str) -> dict:
    """The verification's figures for each N of ``samples`` and both rules."""
    start = time.perf_counter()
    values, costs, hold_steps = rollout_samples(cert, env, VerifySettings(max(samples), hold=hold))
    out = {"verification_seconds": time.perf_counter() - start, "hold": hold, "hold_steps": hold_steps,
           "verified": {}}
    # Each N is verified on the first N rollouts of one uniform draw: the smaller N's samples are
    # a uniform draw too, so each figure is a verification of its own, and they share their states.
    for n in sorted(samples):
        v, j = values[:n].numpy(), costs[:n].numpy()
        out["verified"][str(n)] = by_rule = {}
        for rule in RULES:
            results = [select_delta(v, j, eps, 1e-10, rule) for eps in EPSILONS]
            by_rule[rule] = {f"mu_{eps:g}": r.mu for eps, r in zip(EPSILONS, results)}
            by_rule[rule].update({f"delta_{eps:g}": r.delta for eps, r in zip(EPSILONS, results)},
                                 unsafe_samples=results[0].unsafe_samples)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=["ham-ca", "ham-nn"])
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--points", type=int, default=4000)
    ap.add_argument("--iterations", type=int, default=40_000)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--decay", type=float, default=0.99995)
    ap.add_argument("--value-scale", type=float, default=350.0, help="c in V = l + tau c O (the paper's car: 7 / 0.02)")
    ap.add_argument("--states", type=int, default=400_000)
    ap.add_argument("--controls", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--augment-rounds", type=int, default=0)
    ap.add_argument("--control-grid", type=int, default=15,
                    help="u_psi: 0 regresses the maximising control (the paper's), n classifies over an n x n grid")
    ap.add_argument("--control-data", default="gradients", choices=["dataset", "gradients"],
                    help="u_psi's samples: H_nu's data, or new ones at the solved value's gradients")
    ap.add_argument("--control-hidden", type=int, nargs="+", default=[64, 64], metavar="WIDTH",
                    help="u_psi's hidden layers")
    ap.add_argument("--control-epochs", type=int, default=30, help="u_psi's epochs")
    ap.add_argument("--control-states", type=int, default=None,
                    help="with --control-data gradients: u_psi's new samples, and each augmentation round's "
                         "(HamNNSettings.augment_states; default --states)")
    ap.add_argument("--widen", type=float, nargs=6, default=[0.0, 0.0, 0.0, 0.0, 2.0, 0.5], metavar="W",
                    help="train DeepReach (and Ham-NN's data) on the box extended by W_i past both faces of each "
                         "coordinate (0 for the heading; all 0: the paper's box); verification stays on the "
                         "paper's box")
    ap.add_argument("--focus-fraction", type=float, default=0.5,
                    help="with --widen: the share of each iteration's states drawn in the paper's box")
    ap.add_argument("--samples", type=int, nargs="+", default=[300_000],
                    help="verification rollouts N; several: one draw of the largest, each N verified on its "
                         "first N (300,000 is the paper code's N, 3,000,000 the paper's text)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--hold", default="control_period", choices=["control_period", "step", "paper"],
                    help="the verification rollouts' safe action: held for the env's control period, "
                         "recomputed every black-box step, or the paper's (see safe_gym.VerifySettings)")
    ap.add_argument("--policies", nargs="+", default=["learned"], choices=["learned", "grid"],
                    help="verify each certificate with its own policy (learned: u_psi, Ham-CA's corners) and/or "
                         "the black-box argmax over the --control-grid grid (Certificate.with_policy('grid'))")
    ap.add_argument("--work-dir", default=None,
                    help="keep the data, checkpoints and certificates here (a rerun resumes or reuses them); "
                         "default: a temporary directory")
    ap.add_argument("--quick", action="store_true")
    add_device(ap)
    args = ap.parse_args()
    if args.quick:
        args.iterations, args.points, args.states, args.controls, args.epochs = 200, 500, 5000, 100, 2
        args.samples = sorted({min(n, 30_000) for n in args.samples})
    if min(args.samples) < 1:
        ap.error(f"--samples must be positive, got {args.samples}")
    torch.set_num_threads(args.threads)
    env = gym.make("safe_gym/SlipCar-v0")
    pretrain = min(1000, args.iterations // 10)
    dr = DeepReachSettings(width=args.width, hidden_layers=args.layers, numpoints=args.points, pretrain_iters=pretrain,
                           counter_end=max(1, args.iterations - pretrain), iterations=args.iterations, lr=args.lr,
                           lr_decay=args.decay, value_scale=args.value_scale, checkpoint_every=500,
                           widen=args.widen if any(args.widen) else None,
                           focus_fraction=args.focus_fraction if any(args.widen) else 0.75)
    hs = HamNNSettings(n_states=args.states, n_controls=args.controls, chunk_states=min(10_000, args.states),
                       fit=FitSettings(epochs=args.epochs, batch_size=1024, patience=15),
                       augment_rounds=args.augment_rounds, control_grid=args.control_grid,
                       control_data=args.control_data, control_hidden=tuple(args.control_hidden),
                       control_fit=FitSettings(epochs=args.control_epochs, batch_size=1000),
                       augment_states=args.control_states)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work_dir or tmp
        for method in args.methods:
            rows.update(run(env, method, dr, hs, args.samples, work, args.hold, args.policies,
                            args.control_grid or 15, args.device))
    info = machine()
    widened = WIDEN_TEXT.format(w=args.widen, f=100 * args.focus_fraction) if any(args.widen) else ""
    result = {"machine": info, "command": command(), "device": args.device, "deepreach": dr.__dict__,
              "ham_nn": hs.to_json(), "samples": args.samples, **rows, "paper": PAPER}
    lines = [
        "## Table I, car row (slip-wheel car, DeepReach, verified)",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, device {args.device}"
        f"{' (' + info['gpu'] + ')' if args.device != 'cpu' else ''}, {info['date']}. "
        f"DeepReach: SIREN {args.layers}x{args.width}, {args.points:,} points per iteration, {args.iterations:,} "
        f"iterations ({pretrain} at tau = 0), Adam {args.lr:g} decayed x{args.decay} per iteration, c = "
        f"{args.value_scale:g}{widened}. Ham-NN: "
        f"{args.states:,} states x {args.controls:,} controls, support H_nu 3x128, {args.epochs} epochs, "
        f"{args.augment_rounds} augmentation round(s), u_psi {'-'.join(map(str, args.control_hidden))} "
        f"({args.control_epochs} epochs) "
        f"{CONTROL_TEXT[args.control_grid > 0].format(n=args.control_grid)} on "
        f"{DATA_TEXT[args.control_data]}. Verification: N = {' and '.join(f'{n:,}' for n in sorted(args.samples))}"
        f"{' (each N on the first N rollouts of one draw)' if len(args.samples) > 1 else ''}, beta = 1e-10, "
        f"{HOLD_TEXT[args.hold]}. mu = % of the box outside the verified safe set."
        f"{GRID_TEXT.format(n=args.control_grid or 15) if 'grid' in args.policies else ''}",
        "",
        "| method | N | mu, eps = 1e-2 | mu, eps = 1e-3 | conditional rule: 1e-2 / 1e-3 | training (s) "
        "| verification (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        for n, by_rule in r["verified"].items():
            j, c = by_rule["joint"], by_rule["conditional"]
            lines.append(f"| {name} | {int(n):,} | {j['mu_0.01']:.2f} % | {j['mu_0.001']:.2f} % | "
                         f"{c['mu_0.01']:.2f} % / {c['mu_0.001']:.2f} % | {r['training_seconds']:.0f} | "
                         f"{r['verification_seconds']:.0f} |")
    lines += [
        "| Ham-NN, paper (GPU) | 300,000 (the code; the text: 3,000,000) | 3.48 % | 4.33 % | | 5400 | |",
        "| Ham-CA, paper (GPU) | 300,000 (the code; the text: 3,000,000) | 3.91 % | 10.30 % | | 1800 | |",
        "",
        "Target (issue 6): Ham-NN at or below the paper's mu at both epsilons. Training: the sum of the parts' own "
        "clocks (data, H_nu, DeepReach, u_psi), which run on across resumed runs, on these 2 cores.",
    ]
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write("car_table", result, markdown)


if __name__ == "__main__":
    main()
