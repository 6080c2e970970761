"""Table I: Ham-NN, Ham-CA, FVI, D-FVI and MB on one system, the same DeepReach budget, verified alike.

Each approach (``safe_gym.compare.TABLE_I``) trains the same SIREN with the same sampling,
curriculum and iterations: Ham-NN, Ham-CA and MB on the HJB residual with their Hamiltonian
estimators, FVI and D-FVI on the Bellman target over a 6 x 6 control grid (D-FVI's discount
annealed 0.99 -> 0.999, the paper's text). Every certificate is verified by the same conformal
procedure (N uniform states of the box, the safe policy rolled out for the horizon with each
action held for the env's control period, beta = 1e-10, the joint rule): mu = % of the box outside
the verified safe set at each epsilon. The safe policy of the non-NN baselines is the argmax over
the control box's corners through the black box (METHOD.md 7.3), Ham-NN's its u_psi.

``--work-dir`` keeps every certificate and verification: a rerun reads the finished ones back and
resumes a cut one. The sizes are what two CPU cores afford; the paper's are GPU sizes.

    python bench/table_one.py --system bicycle              # ~1 h here
    python bench/table_one.py --system car --iterations 40000 --work-dir runs/table_car
    python bench/table_one.py --quick                       # a smoke run, writes nothing
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace

import gymnasium as gym
import torch
from _report import add_device, command, machine, write

from reach.deepreach import DeepReachSettings
from reach.ensemble import EnsembleSettings
from reach.ham_nn import HamNNSettings
from reach.training import FitSettings
from safe_gym.compare import TABLE_I, compare
from safe_gym.pipeline import compute_certificate
from safe_gym.verification import VerifySettings, verify

SYSTEMS = {"bicycle": "safe_gym/Bicycle-v0", "car": "safe_gym/SlipCar-v0"}
# The paper's Table I (RTX 3090): mu at 1e-2 and 1e-3 [%], training hours.
PAPER = {"car": {"Ham-NN": (3.48, 4.33, 1.5), "Ham-CA": (3.91, 10.30, 0.5), "FVI": (5.03, 7.43, 7.8),
                 "D-FVI": (3.78, 8.50, 9.5), "MB": (5.56, 5.56, 2.0)}}
EPSILONS = (1e-2, 1e-3)
# The paper's disturbance bound: d = sigma for the car (and this package's other drawn-state systems).
DISTURBANCE = {"bicycle": 1.0, "car": 1.0}


def settings(args) -> tuple[DeepReachSettings, HamNNSettings, EnsembleSettings]:
    pretrain = min(1000, args.iterations // 10)
    deepreach = DeepReachSettings(width=args.width, hidden_layers=args.layers, numpoints=args.points,
                                  pretrain_iters=pretrain, counter_end=max(1, args.iterations - pretrain),
                                  iterations=args.iterations, lr=args.lr, lr_decay=args.decay,
                                  checkpoint_every=500)
    ham_nn = HamNNSettings(n_states=args.states, n_controls=args.controls, chunk_states=min(10_000, args.states),
                           fit=FitSettings(epochs=args.epochs, batch_size=1024, patience=15))
    mb = EnsembleSettings(n_samples=args.states, width=args.mb_width, disturbance=DISTURBANCE[args.system],
                          fit=FitSettings(epochs=args.epochs, batch_size=1000, lr=1e-3, patience=5))
    return deepreach, ham_nn, mb


def grid_reference(env, samples: int) -> dict:
    """The env's default certificate (Ham-CA on its grid), verified as the rows are: what a
    converged value of the same system verifies to."""
    start = time.perf_counter()
    cert = compute_certificate(env, verify=False, progress=False)
    trained = time.perf_counter() - start
    checked = verify(cert, env, VerifySettings(n_samples=samples, epsilons=EPSILONS), progress=False)
    results = checked.verification
    return {"name": "grid", "mu": {r.epsilon: r.mu for r in results}, "delta": {r.epsilon: r.delta for r in results},
            "training_seconds": trained, "verification_seconds": checked.provenance["verification"]["seconds"]}


def markdown(args, rows, grid_row, deepreach, ham_nn, mb, info) -> str:
    lines = [
        f"## Table I on the {args.system} (five methods, one DeepReach budget, verified alike)",
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, device {args.device}"
        f"{' (' + info['gpu'] + ')' if args.device != 'cpu' else ''}, {info['date']}. "
        f"DeepReach for every method: SIREN {deepreach.hidden_layers}x{deepreach.width}, {deepreach.numpoints:,} "
        f"points, {deepreach.iterations:,} iterations, Adam {deepreach.lr:g}. Ham-NN: {ham_nn.n_states:,} states x "
        f"{ham_nn.n_controls:,} controls. MB: {mb.n_models} control-affine nets of width {mb.width}, "
        f"{mb.n_samples:,} transitions, d = {mb.disturbance:g} sigma. FVI and D-FVI: a {deepreach.bellman_nodes} x "
        f"{deepreach.bellman_nodes} control grid, {deepreach.bellman_dt * 1000:g} ms steps, D-FVI's gamma "
        f"{deepreach.gamma[0]:g} -> {deepreach.gamma[1]:g}. Verification: N = {args.samples:,}, beta = 1e-10, the "
        "joint rule, each safe action held for the env's control period. mu = % of the box outside the verified "
        "safe set; training and verification in seconds on these cores.",
        "",
        "| method | mu, eps = 1e-2 | mu, eps = 1e-3 | delta(1e-2) | delta(1e-3) | training (s) | verification (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['name']} | {r['mu'][1e-2]:.2f} % | {r['mu'][1e-3]:.2f} % | {r['delta'][1e-2]:.3f} | "
                     f"{r['delta'][1e-3]:.3f} | {r['training_seconds']:.0f} | {r['verification_seconds']:.0f} |")
    for name, (mu2, mu3, hours) in PAPER.get(args.system, {}).items():
        lines.append(f"| {name}, paper (GPU) | {mu2:.2f} % | {mu3:.2f} % | | | {hours * 3600:.0f} | |")
    g = grid_row
    lines.append(f"| Ham-CA on the grid (the env's default certificate) | {g['mu'][1e-2]:.2f} % | "
                 f"{g['mu'][1e-3]:.2f} % | "
                 f"{g['delta'][1e-2]:.3f} | {g['delta'][1e-3]:.3f} | {g['training_seconds']:.0f} | "
                 f"{g['verification_seconds']:.0f} |")
    best = {eps: min(rows, key=lambda r: r["mu"][eps])["name"] for eps in EPSILONS}
    lines += ["", f"Lowest mu here: {best[1e-2]} at eps = 1e-2, {best[1e-3]} at eps = 1e-3 "
              "(the paper's claim: Ham-NN at both)."]
    if all(r["mu"][1e-3] > g["mu"][1e-3] for r in rows):
        lines.append("Every DeepReach row verifies a smaller safe set than the grid's certificate of the same "
                     "system: at this budget the networks have not converged, and the table shows the comparison "
                     "being made more than which method wins (DeepReach on the bicycle needed some 60,000 "
                     "iterations to match the grid, bench/deepreach_bicycle.py).")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", default="bicycle", choices=sorted(SYSTEMS))
    ap.add_argument("--methods", nargs="+", default=[a.name for a in TABLE_I], choices=[a.name for a in TABLE_I])
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--decay", type=float, default=0.9999)
    ap.add_argument("--states", type=int, default=100_000, help="Ham-NN's states and MB's transitions")
    ap.add_argument("--controls", type=int, default=500, help="Ham-NN's controls per state")
    ap.add_argument("--epochs", type=int, default=30, help="Ham-NN's and each MB model's epochs")
    ap.add_argument("--mb-width", type=int, default=64)
    ap.add_argument("--samples", type=int, default=30_000, help="verification rollouts N")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work-dir", default=None, help="keep certificates and rollouts here (a rerun resumes)")
    ap.add_argument("--quick", action="store_true")
    add_device(ap)
    args = ap.parse_args()
    if args.quick:
        args.iterations, args.points, args.states, args.controls, args.epochs = 60, 200, 3000, 20, 1
        args.samples = 25_000
    torch.set_num_threads(args.threads)
    env = gym.make(SYSTEMS[args.system])
    deepreach, ham_nn, mb = settings(args)
    approaches = [replace(a, method=mb) if a.method == "mb" else a for a in TABLE_I if a.name in args.methods]
    with tempfile.TemporaryDirectory() as tmp:
        rows = compare(env, approaches, deepreach=deepreach, ham_nn=ham_nn, work_dir=args.work_dir or tmp,
                       verification=VerifySettings(n_samples=args.samples, epsilons=EPSILONS), device=args.device)
    for r in rows:
        r.pop("certificate")
    grid_row = grid_reference(env, args.samples)
    info = machine()
    page = markdown(args, rows, grid_row, deepreach, ham_nn, mb, info)
    print(page)
    if not args.quick:
        data = {"machine": info, "command": command(), "device": args.device, "deepreach": deepreach.__dict__,
                "ham_nn": ham_nn.to_json(),
                "mb": mb.to_json(), "samples": args.samples,
                "rows": [dict(r, mu={str(k): v for k, v in r["mu"].items()},
                              delta={str(k): v for k, v in r["delta"].items()}) for r in rows],
                "grid": dict(grid_row, mu={str(k): v for k, v in grid_row["mu"].items()},
                             delta={str(k): v for k, v in grid_row["delta"].items()}),
                "paper": PAPER.get(args.system)}
        write(f"table_one_{args.system}", data, page)


if __name__ == "__main__":
    main()
