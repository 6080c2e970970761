"""The ``safe-gym`` command."""

from __future__ import annotations

import argparse
import sys

import gymnasium as gym

ENV_ALIASES = {"bicycle": "safe_gym/Bicycle-v0"}


def _make(name: str) -> gym.Env:
    import safe_gym  # noqa: F401 - registers the ids

    return gym.make(ENV_ALIASES.get(name.lower(), name))


def _demo(args: argparse.Namespace) -> int:
    from safe_gym.checks import estimator_table, markdown

    env = _make(args.env)
    print(f"Hamiltonian estimators from black-box queries of {env.spec.id} "
          f"vs its white-box model, {args.pairs} random (x, p) pairs, float64:\n")
    print(markdown(estimator_table(env, n_pairs=args.pairs, seed=args.seed)))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="safe-gym", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the bicycle end to end on a small default")
    demo.add_argument("--env", default="bicycle", help="env id or alias (default: bicycle)")
    demo.add_argument("--pairs", type=int, default=10_000, help="random (x, p) pairs to check")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(run=_demo)
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
