"""The ``safe-gym`` command: certify, verify, evaluate, demo, check."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import gymnasium as gym

ENV_ALIASES = {"bicycle": "safe_gym/Bicycle-v0", "slipcar": "safe_gym/SlipCar-v0",
               "quadruped": "safe_gym/Quadruped-v0"}
DEMO_GRID = (21, 21, 11, 21, 7)


def _make(name: str, **kwargs) -> gym.Env:
    import safe_gym  # noqa: F401 - registers the ids

    return gym.make(ENV_ALIASES.get(name.lower(), name), **kwargs)


def _env_kwargs(text: str | None) -> dict:
    try:
        kwargs = json.loads(text) if text else {}
    except json.JSONDecodeError as e:
        raise SystemExit(f"--env-kwargs must be a JSON object, got {text!r}: {e}") from None
    if not isinstance(kwargs, dict):
        raise SystemExit(f"--env-kwargs must be a JSON object, got {text!r}")
    return kwargs


def _load_agent(spec: str):
    """'random', 'goal', or an SB3 model file as [algo:]path.zip (default algo: ppo)."""
    if spec in ("random", "goal"):
        return spec
    algo, _, path = spec.rpartition(":") if ":" in spec and not spec.startswith("/") else ("ppo", "", spec)
    import stable_baselines3

    cls = getattr(stable_baselines3, algo.upper(), None)
    if cls is None:
        raise SystemExit(f"unknown SB3 algorithm {algo!r} in --agent {spec}")
    return cls.load(path, device="cpu")


def cmd_certify(args) -> int:
    import safe_gym

    env = _make(args.env, **_env_kwargs(args.env_kwargs))
    start = time.perf_counter()
    learned = {}
    if args.method == "ham-nn":
        from reach.training import FitSettings
        from safe_gym.ham_nn import HamNNSettings

        if args.margin and args.calibrated_margin:
            raise SystemExit("give --margin or --calibrated-margin, not both")
        hs = HamNNSettings()
        hs = HamNNSettings(n_states=args.states or hs.n_states, n_controls=args.controls or hs.n_controls,
                           chunk_states=min(hs.chunk_states, args.states or hs.n_states),
                           fit=FitSettings(**{**asdict(hs.fit), "epochs": args.epochs or hs.fit.epochs}),
                           augment_rounds=args.augment_rounds, margin=args.margin or 0.0,
                           calibrated_margin=args.calibrated_margin or 0.0, control_grid=args.control_grid or 0,
                           control_data=args.control_data or "dataset")
        learned = {"ham_nn": hs, "work_dir": args.work_dir}
    elif any(v is not None for v in (args.states, args.controls, args.epochs, args.work_dir, args.margin,
                                     args.calibrated_margin, args.control_grid, args.control_data)):
        raise SystemExit("--states, --controls, --epochs, --margin, --calibrated-margin, --control-grid, "
                         "--control-data and --work-dir are for --method ham-nn")
    given = {k: getattr(args, k) for k in ("iterations", "width", "points", "widen")}
    if args.solver == "deepreach":
        from reach.deepreach import DeepReachSettings

        d = DeepReachSettings()
        iterations = given["iterations"] or d.iterations
        pretrain = min(d.pretrain_iters, iterations // 10)
        learned["deepreach"] = DeepReachSettings(
            width=given["width"] or d.width, numpoints=given["points"] or d.numpoints, iterations=iterations,
            pretrain_iters=pretrain, counter_end=max(1, iterations - pretrain), widen=given["widen"],
            focus_fraction=0.5 if given["widen"] else d.focus_fraction)
    elif any(v is not None for v in given.values()):
        raise SystemExit("--iterations, --width, --points and --widen are for --solver deepreach")
    cert = safe_gym.compute_certificate(env, method=args.method, solver=args.solver,
                                        grid_shape=tuple(args.grid) if args.grid else None, horizon=args.horizon,
                                        accuracy=args.accuracy, seed=args.seed, checkpoint=args.checkpoint,
                                        compile="auto" if args.compile is None else args.compile,
                                        verify=args.verify, **learned)
    cert.save(args.output)
    where = f"grid {cert.provenance['grid_shape']}" if args.solver == "grid" else "DeepReach"
    print(f"certificate for {env.spec.id} ({args.method}, {where}) written to {args.output} in "
          f"{time.perf_counter() - start:.1f} s")
    return 0


def cmd_evaluate(args) -> int:
    import safe_gym

    env = _make(args.env, **_env_kwargs(args.env_kwargs))
    cert = safe_gym.Certificate.load(args.certificate, env=env)
    table = safe_gym.evaluate(env, _load_agent(args.agent), episodes=args.episodes, seed=args.seed,
                              certificate=cert, threshold=args.threshold, max_steps=args.max_steps)
    print({"markdown": table.to_markdown, "csv": table.to_csv, "json": table.to_json}[args.format]())
    return 0


def cmd_verify(args) -> int:
    import safe_gym
    from safe_gym.verification import verify_certificate

    if args.grid_policy is not None:  # refused before any loading or rollout
        if args.output is None:
            raise SystemExit("--grid-policy makes another certificate: name it with -o/--output")
        if args.grid_policy < 2:
            raise SystemExit(f"--grid-policy needs at least 2 nodes per control axis, got {args.grid_policy}")
    env = _make(args.env, **_env_kwargs(args.env_kwargs))
    cert = safe_gym.Certificate.load(args.certificate, env=env)
    if args.grid_policy is not None:
        cert = cert.with_policy("grid", nodes=args.grid_policy)
    try:
        results = verify_certificate(cert, env, args.samples, tuple(args.epsilon), args.beta, rule=args.rule,
                                     seed=args.seed, hold=args.hold, falls=args.falls, guard=args.guard,
                                     checkpoint=args.checkpoint)
    except ValueError as e:  # settings this env or certificate cannot take: said before any rollout
        raise SystemExit(f"safe-gym verify: {e}") from None
    print("| epsilon | delta | violations kept | samples counted | bound reached | mu (% of the box) |")
    print("|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r.epsilon:g} | {r.delta:.4g} | {r.k} | {r.n} | {r.epsilon_reached:.4g} | {r.mu:.2f} |")
    out = args.output or args.certificate
    cert.save(out)
    print(f"threshold {cert.threshold:.4g} (epsilon {cert.epsilon:g}, beta {cert.beta:g}, {args.rule}) "
          f"written to {out}")
    return 0


def cmd_demo(args) -> int:
    from safe_gym.demo import run_demo

    run_demo(Path(args.out), grid_shape=tuple(args.grid), episodes=args.episodes, seed=args.seed)
    return 0


def cmd_check(args) -> int:
    from safe_gym.checks import estimator_table, markdown

    kwargs = _env_kwargs(args.env_kwargs)
    if args.env_kwargs is None and ENV_ALIASES.get(args.env.lower(), args.env) == "safe_gym/Bicycle-v0":
        # The white-box model is the paper's unconstrained equations; the default envelope
        # saturates on the box's faces, where the two rightly differ.
        kwargs = {"envelope": "paper"}
    env = _make(args.env, **kwargs)
    print(f"Hamiltonian estimators from black-box queries of {env.spec.id} {kwargs or ''} "
          f"vs its white-box model, {args.pairs} random (x, p) pairs, float64:\n")
    print(markdown(estimator_table(env, n_pairs=args.pairs, seed=args.seed)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from safe_gym.estimators import METHODS

    parser = argparse.ArgumentParser(prog="safe-gym", description="Reachability certificates and safety "
                                     "filters for black-box Gymnasium environments.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("certify", help="compute a certificate for an env")
    p.add_argument("env", help="env id or alias (bicycle)")
    p.add_argument("--method", default="ham-ca", choices=sorted(METHODS))
    p.add_argument("--solver", default="grid", choices=["grid", "deepreach"])
    p.add_argument("--grid", type=int, nargs="+", help="nodes per state axis (default: the env's)")
    p.add_argument("--horizon", type=float, help="seconds (default: the env's)")
    p.add_argument("--accuracy", default="high", choices=["low", "medium", "high", "very_high"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint", help="file for the solve's checkpoint (resumes if present)")
    p.add_argument("--compile", dest="compile", action="store_true", default=None, help="force torch.compile")
    p.add_argument("--no-compile", dest="compile", action="store_false", help="force eager")
    p.add_argument("--env-kwargs", help="JSON keyword arguments for gym.make")
    p.add_argument("--states", type=int, help="ham-nn: states to label (default 500000)")
    p.add_argument("--controls", type=int, help="ham-nn: controls per state (default 10000)")
    p.add_argument("--epochs", type=int, help="ham-nn: H_nu's training epochs (default 100)")
    p.add_argument("--augment-rounds", type=int, default=1, help="ham-nn: Remark 1's rounds (default 1)")
    p.add_argument("--work-dir", help="ham-nn: data and checkpoints; a rerun with it resumes")
    p.add_argument("--control-grid", type=int, help="ham-nn: u_psi classifies over an n-per-axis control grid "
                   "(default 0: a regression)")
    p.add_argument("--control-data", choices=["dataset", "gradients"],
                   help="ham-nn: u_psi learns on H_nu's data (default) or at the solved value's gradients")
    p.add_argument("--margin", type=float, help="ham-nn: solve with H_nu - margin |p|, a conservative shift "
                   "(default 0)")
    p.add_argument("--calibrated-margin", type=float, help="ham-nn: solve with H_nu - sum_i c_i |p_i|, c = this "
                   "factor x the per-coordinate bound of 99.9%% of H_nu's held-out overestimates (not with --margin)")
    p.add_argument("--iterations", type=int, help="deepreach: training iterations (default 101000; the first "
                   "1000 or a tenth at tau = 0, the rest under the curriculum)")
    p.add_argument("--width", type=int, help="deepreach: SIREN width (default 256)")
    p.add_argument("--points", type=int, help="deepreach: states per iteration (default 10000)")
    p.add_argument("--widen", type=float, nargs="+", metavar="W", help="deepreach: train on the box extended by W_i "
                   "past both faces of coordinate i (0 on periodic ones), half of each iteration's states in the "
                   "env's box; the certificate keeps the env's box")
    p.add_argument("--no-verify", dest="verify", action="store_false", default="auto",
                   help="leave the certificate unverified (default: verified where cheap, the bicycle's "
                   "30,000 rollouts; else run safe-gym verify)")
    p.add_argument("-o", "--output", required=True, help="certificate directory to write")
    p.set_defaults(run=cmd_certify)

    p = sub.add_parser("evaluate", help="filtered vs unfiltered rollouts of an agent")
    p.add_argument("env")
    p.add_argument("--certificate", required=True)
    p.add_argument("--agent", default="random", help="random, goal, or [ppo:|sac:...]model.zip")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threshold", type=float, help="default: the certificate's verified delta")
    p.add_argument("--max-steps", type=int, help="cut each episode there (default: the env's time limit)")
    p.add_argument("--format", default="markdown", choices=["markdown", "csv", "json"])
    p.add_argument("--env-kwargs", help="JSON keyword arguments for gym.make")
    p.set_defaults(run=cmd_evaluate)

    p = sub.add_parser("verify", help="conformal verification: the threshold delta and the verified BRT volume")
    p.add_argument("env")
    p.add_argument("--certificate", required=True)
    p.add_argument("--env-kwargs", help="JSON keyword arguments for gym.make")
    p.add_argument("--samples", type=int, default=300_000)
    p.add_argument("--epsilon", type=float, nargs="+", default=[1e-2, 1e-3])
    p.add_argument("--beta", type=float, default=1e-10)
    p.add_argument("--rule", default="joint", choices=["joint", "conditional"])
    p.add_argument("--hold", default="control_period", choices=["control_period", "step", "paper"],
                   help="the rollouts' safe action: held for the env's control period, recomputed every "
                        "black-box step, or re-evaluated every 2.5 ms at the time-to-go (the paper's)")
    p.add_argument("--falls", default="violation", choices=["violation", "margin"],
                   help="a reported fall (the quadruped's) is unsafe whatever V, or judged by l alone")
    p.add_argument("--guard", type=int, default=0, metavar="PERIODS",
                   help="verify the guarded safe policy (safe_gym.guard; envs rolled out through env copies): its "
                        "command overruled where, held PERIODS control periods, it fails (default 0: none)")
    p.add_argument("--checkpoint", metavar="FILE",
                   help="keep the rollouts in FILE as they finish (safetensors): a stopped verification resumes from "
                        "it, a finished one reads them back; a file from other settings is refused")
    p.add_argument("--grid-policy", type=int, metavar="NODES",
                   help="verify the value with another safe policy: the black-box argmax over NODES per "
                        "control axis (Certificate.with_policy('grid')); needs -o")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", help="certificate directory to write (default: the input, updated)")
    p.set_defaults(run=cmd_verify)

    p = sub.add_parser("demo", help="the bicycle end to end on a small grid: certify, evaluate, plot, report")
    p.add_argument("-o", "--out", "--output", dest="out", default="safe-gym-demo",
                   help="output folder (report.md, PNGs, the certificate)")
    p.add_argument("--grid", type=int, nargs=5, default=list(DEMO_GRID))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=cmd_demo)

    p = sub.add_parser("check", help="black-box Hamiltonian estimators against an env's white-box model")
    p.add_argument("--env", default="bicycle")
    p.add_argument("--env-kwargs", help='JSON keyword arguments for gym.make (default for the bicycle: '
                   '{"envelope": "paper"}, the system its white-box model describes)')
    p.add_argument("--pairs", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=cmd_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
