"""The ``safe-gym`` command: certify, verify, evaluate, train, demo, check.

A user's mistake (an unknown env, a bad value, a missing or foreign file) is one line on
stderr, ``safe-gym <command>: error: ...``, and exit status 2, argparse's convention; a
traceback only with ``--debug`` or for a bug.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import gymnasium as gym

from safe_gym.cli_parser import build_parser

__all__ = ["ENV_ALIASES", "UsageError", "build_parser", "main"]

ENV_ALIASES = {"bicycle": "safe_gym/Bicycle-v0", "slipcar": "safe_gym/SlipCar-v0",
               "quadruped": "safe_gym/Quadruped-v0"}


SB3_ALGORITHMS = ("a2c", "ddpg", "dqn", "ppo", "sac", "td3")


class UsageError(Exception):
    """A mistake in the command line: said in one line, exit status 2."""


# What a user's input can raise on its way in; anything else is a bug and keeps its traceback.
USER_ERRORS = (UsageError, ValueError, OSError, gym.error.Error)


def _make(name: str, **kwargs) -> gym.Env:
    import safe_gym  # noqa: F401 - registers the ids

    env_id = ENV_ALIASES.get(name.lower(), name)
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        known = sorted(ENV_ALIASES) + sorted(k for k in gym.registry if k.startswith("safe_gym/"))
        raise UsageError(f"unknown env {name!r} ({e}); known here: {', '.join(known)}, or any registered "
                         "Gymnasium id") from None
    except TypeError as e:  # the env's constructor refused a keyword of --env-kwargs
        raise UsageError(f"{env_id} does not take --env-kwargs {json.dumps(kwargs)}: {e}") from None
    except ImportError as e:  # a "module:Env-v0" id whose module is not installed
        raise UsageError(f"env {name!r}: {e}") from None


def _env_kwargs(text: str | None) -> dict:
    try:
        kwargs = json.loads(text) if text else {}
    except json.JSONDecodeError as e:
        raise UsageError(f"--env-kwargs must be a JSON object, got {text!r}: {e}") from None
    if not isinstance(kwargs, dict):
        raise UsageError(f"--env-kwargs must be a JSON object, got {text!r}")
    return kwargs


def _load_agent(spec: str):
    """'random', 'goal', or an SB3 model file as [algo:]path.zip (default algo: ppo). The file
    is loaded by SB3, which unpickles it: an agent file is code, unlike a certificate."""
    if spec in ("random", "goal"):
        return spec
    prefix, sep, rest = spec.partition(":")  # "sac:model.zip"; "C:\\m\\model.zip" is a path
    algo, path = (prefix, rest) if sep and prefix.lower() in SB3_ALGORITHMS else ("ppo", spec)
    if not Path(path).is_file() and not Path(path + ".zip").is_file():
        raise UsageError(f"--agent {spec}: no file {path}; give random, goal, or an SB3 model file")
    try:
        import stable_baselines3
    except ImportError:
        raise UsageError(f"--agent {spec}: agent files need Stable-Baselines3: "
                         "pip install 'safe-gym-reach[sb3]'") from None

    cls = getattr(stable_baselines3, algo.upper(), None)
    if cls is None or not isinstance(cls, type) or not hasattr(cls, "load"):
        raise UsageError(f"unknown SB3 algorithm {algo!r} in --agent {spec}")
    try:
        return cls.load(path, device="cpu")
    except Exception as e:  # noqa: BLE001 - SB3 raises what its zip reader raises
        raise UsageError(f"--agent {spec}: {algo.upper()} cannot load it: {' '.join(str(e).split())}") from None


def _certificate(path: str, env: gym.Env):
    import safe_gym

    try:
        return safe_gym.Certificate.load(path, env=env)
    except FileNotFoundError:
        raise UsageError(f"--certificate {path}: no certificate there (make one with safe-gym certify)") from None


def cmd_certify(args) -> int:
    import safe_gym
    from safe_gym.certificate_files import check_target

    check_target(args.output, args.overwrite)  # before the computation, not after it
    env = _make(args.env, **_env_kwargs(args.env_kwargs))
    start = time.perf_counter()
    method, solver = _estimator(args), _solver(args)
    cert = safe_gym.compute_certificate(env, method, solver, horizon=args.horizon, seed=args.seed,
                                        verify=args.verify, work_dir=args.work_dir)
    cert.save(args.output, overwrite=args.overwrite)
    where = f"grid {cert.provenance['grid_shape']}" if args.solver == "grid" else "DeepReach"
    print(f"certificate for {env.spec.id} ({args.method}, {where}) written to {args.output} in "
          f"{time.perf_counter() - start:.1f} s")
    return 0


def _estimator(args):
    """certify's estimator: the method's name, or Ham-NN's object from its flags."""
    from safe_gym.estimators import HamNN

    method = args.method
    if args.method == "ham-nn":
        from reach.ham_nn import HamNNSettings
        from reach.training import FitSettings

        if args.margin and args.calibrated_margin:
            raise UsageError("give --margin or --calibrated-margin, not both")
        hs = HamNNSettings()
        hs = HamNNSettings(n_states=args.states or hs.n_states, n_controls=args.controls or hs.n_controls,
                           chunk_states=min(hs.chunk_states, args.states or hs.n_states),
                           fit=FitSettings(**{**asdict(hs.fit), "epochs": args.epochs or hs.fit.epochs}),
                           augment_rounds=args.augment_rounds, margin=args.margin or 0.0,
                           calibrated_margin=args.calibrated_margin or 0.0, control_grid=args.control_grid or 0,
                           control_data=args.control_data or "dataset")
        method = HamNN(hs, compile="auto" if args.compile is None else args.compile)
    elif any(v is not None for v in (args.states, args.controls, args.epochs, args.work_dir, args.margin,
                                     args.calibrated_margin, args.control_grid, args.control_data)):
        raise UsageError("--states, --controls, --epochs, --margin, --calibrated-margin, --control-grid, "
                         "--control-data and --work-dir are for --method ham-nn")
    return method


def _solver(args):
    """certify's solver object from its flags."""
    from safe_gym.solvers import DeepReachSolver, GridSolver

    given = {k: getattr(args, k) for k in ("iterations", "width", "points", "widen", "objective")}
    if args.solver == "deepreach":
        from reach.deepreach import DeepReachSettings

        d = DeepReachSettings()
        iterations = given["iterations"] or d.iterations
        pretrain = min(d.pretrain_iters, iterations // 10)
        solver = DeepReachSolver(DeepReachSettings(
            width=given["width"] or d.width, numpoints=given["points"] or d.numpoints, iterations=iterations,
            pretrain_iters=pretrain, counter_end=max(1, iterations - pretrain), widen=given["widen"],
            focus_fraction=0.5 if given["widen"] else d.focus_fraction, objective=given["objective"] or d.objective),
            checkpoint=args.checkpoint)
    elif any(v is not None for v in given.values()):
        raise UsageError("--iterations, --width, --points, --widen and --objective are for --solver deepreach")
    else:
        solver = GridSolver(tuple(args.grid) if args.grid else None, accuracy=args.accuracy,
                            compile="auto" if args.compile is None else args.compile, checkpoint=args.checkpoint)
    return solver


def cmd_evaluate(args) -> int:
    import safe_gym
    from safe_gym.training import ValueObservation

    env = _make(args.env, **_env_kwargs(args.env_kwargs))
    cert = _certificate(args.certificate, env)
    agent = _load_agent(args.agent)
    if _sees_value(agent, env):  # trained on the recipe: it runs only through the filter, seeing V's margin
        deployed = ValueObservation(safe_gym.SafetyFilterWrapper(env, cert, threshold=args.threshold))
        table = safe_gym.evaluate(deployed, agent, episodes=args.episodes, seed=args.seed, max_steps=args.max_steps,
                                  label="V's margin observed,")
    else:
        table = safe_gym.evaluate(env, agent, episodes=args.episodes, seed=args.seed, certificate=cert,
                                  threshold=args.threshold, max_steps=args.max_steps)
    print({"markdown": table.to_markdown, "csv": table.to_csv, "json": table.to_json}[args.format]())
    return 0


def cmd_verify(args) -> int:
    from safe_gym.verification import VerifySettings, verify

    if args.grid_policy is not None:  # refused before any loading or rollout
        if args.output is None:
            raise UsageError("--grid-policy makes another certificate: name it with -o/--output")
    from safe_gym.certificate_files import check_target

    out = args.output or args.certificate
    check_target(out, overwrite=args.overwrite or out == args.certificate)  # before any rollout
    env = _make(args.env, **_env_kwargs(args.env_kwargs))
    cert = _certificate(args.certificate, env)
    if args.grid_policy is not None:
        cert = cert.with_policy("grid", nodes=args.grid_policy)
    settings = VerifySettings(args.samples, tuple(args.epsilon), args.beta, rule=args.rule, seed=args.seed,
                              hold=args.hold, falls=args.falls, guard=args.guard)
    cert = verify(cert, env, settings, checkpoint=args.checkpoint)
    results = cert.verification
    print("| epsilon | delta | violations kept | samples counted | bound reached | mu (% of the box) |")
    print("|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r.epsilon:g} | {r.delta:.4g} | {r.k} | {r.n} | {r.epsilon_reached:.4g} | {r.mu:.2f} |")
    cert.save(out, overwrite=True)  # checked above: the input, or a certificate --overwrite may replace
    print(f"threshold {cert.threshold:.4g} (epsilon {cert.epsilon:g}, beta {cert.beta:g}, {args.rule}) "
          f"written to {out}")
    return 0


def _sees_value(agent, env: gym.Env) -> bool:
    """An SB3 agent whose observation is the env's with one more entry: V's margin
    (safe_gym.training.ValueObservation, the training recipe)."""
    space = getattr(agent, "observation_space", None)
    shape = getattr(env.observation_space, "shape", None)
    return space is not None and shape is not None and len(shape) == 1 and space.shape == (shape[0] + 1,)


def cmd_train(args) -> int:
    import zipfile

    from reach._files import check_file_target, replace_atomically

    if args.certificate is None and not args.unfiltered:
        raise UsageError("train needs --certificate (the filter it trains through), or --unfiltered")
    out = Path(args.output if Path(args.output).suffix else args.output + ".zip")
    check_file_target(out, "-o")
    if out.exists() and not (args.overwrite and zipfile.is_zipfile(out)):
        raise UsageError(f"-o {out} exists: pass --overwrite to replace a model file" if zipfile.is_zipfile(out)
                         else f"-o {out} exists and is not a model file: it is never replaced")
    try:
        import stable_baselines3
    except ImportError:
        raise UsageError("training needs Stable-Baselines3: pip install 'safe-gym-reach[sb3]'") from None
    import safe_gym
    from safe_gym.sb3 import SafetyLogger
    from safe_gym.training import EndOnIntervention, SafeResets, ValueObservation

    env = _make(args.env, **_env_kwargs(args.env_kwargs))
    logger = SafetyLogger()
    if args.unfiltered:
        train_env = env
    else:
        filtered = safe_gym.SafetyFilterWrapper(env, _certificate(args.certificate, env))
        train_env = ValueObservation(SafeResets(EndOnIntervention(filtered)))
    start = time.perf_counter()
    model = getattr(stable_baselines3, args.algo.upper())("MlpPolicy", train_env, seed=args.seed, device="cpu")
    model.learn(args.steps, callback=None if args.unfiltered else logger)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            model.save(handle)

    replace_atomically(out, write)
    how = "unfiltered" if args.unfiltered else (f"through the filter: {logger.failures} failures, "
                                                f"{logger.interventions / max(logger.steps, 1):.3f} interventions "
                                                "per step")
    print(f"{args.algo.upper()} trained {args.steps} steps on {env.spec.id} {how}, in "
          f"{time.perf_counter() - start:.0f} s; written to {out}\n"
          f"evaluate it: safe-gym evaluate {args.env} --certificate {args.certificate or 'CERT'} "
          f"--agent {args.algo}:{out}")
    return 0


def cmd_demo(args) -> int:
    from safe_gym.demo import check_demo_folder, run_demo

    check_demo_folder(Path(args.out))
    run_demo(Path(args.out), grid_shape=args.grid, episodes=args.episodes, seed=args.seed)
    return 0


def cmd_check(args) -> int:
    from safe_gym.checks import estimator_table, markdown

    kwargs = _env_kwargs(args.env_kwargs)
    if args.env_kwargs is None and ENV_ALIASES.get(args.env.lower(), args.env) == "safe_gym/Bicycle-v0":
        # The white-box model is the paper's unconstrained equations; the default envelope
        # saturates on the box's faces, where the two rightly differ.
        kwargs = {"envelope": "paper"}
    env = _make(args.env, **kwargs)
    table = markdown(estimator_table(env, n_pairs=args.pairs, seed=args.seed))  # an env without a model: refused
    print(f"Hamiltonian estimators from black-box queries of {env.spec.id} {kwargs or ''} "
          f"vs its white-box model, {args.pairs} random (x, p) pairs, float64:\n")
    print(table)
    return 0


COMMANDS = {"certify": cmd_certify, "evaluate": cmd_evaluate, "verify": cmd_verify, "train": cmd_train,
            "demo": cmd_demo, "check": cmd_check}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or args.debug_anywhere
    shown = warnings.showwarning
    if not debug:  # a warning is a line for the user, not a source location
        warnings.showwarning = lambda message, category, *_, **__: print(
            f"safe-gym {args.command}: warning: {' '.join(str(message).split())}", file=sys.stderr)
    try:
        return COMMANDS[args.command](args)
    except USER_ERRORS as e:
        if debug:
            raise
        message = " ".join(str(e).split()) or type(e).__name__  # one line, whatever the message
        print(f"safe-gym {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"safe-gym {args.command}: interrupted (a run given the same --checkpoint or --work-dir "
              "resumes)", file=sys.stderr)
        return 130
    finally:
        warnings.showwarning = shown


if __name__ == "__main__":
    sys.exit(main())
