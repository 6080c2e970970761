"""The ``safe-gym`` command line's arguments: every option checked as it is parsed (a bad value
is argparse's one-line error and exit 2) and shown with its default in ``--help``."""

from __future__ import annotations

import argparse
import math

from safe_gym._version import __version__


def integer(low: int):
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
        if n < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
        return n
    parse.__name__ = f"integer >= {low}"
    return parse


def real(low: float | None = None, high: float | None = None, *, open_ends: bool = False):
    """A finite float in [low, high] ((low, high) with ``open_ends``)."""
    span = f"{'(' if open_ends else '['}{low if low is not None else '-inf'}, " \
           f"{high if high is not None else 'inf'}{')' if open_ends else ']'}"

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            x = math.nan
        outside = (low is not None and (x < low or (open_ends and x == low))) or \
                  (high is not None and (x > high or (open_ends and x == high)))
        if not math.isfinite(x) or outside:
            where = "" if low is None and high is None else f" in {span}"
            raise argparse.ArgumentTypeError(f"must be a finite number{where}, got {text!r}")
        return x
    parse.__name__ = f"number in {span}"
    return parse


class _Parser(argparse.ArgumentParser):
    """argparse's parser, its errors in one line (with where to look) instead of the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Help(argparse.HelpFormatter):
    """Each option's default after its help, unless the help already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        shown = action.option_strings and action.default is not None and action.default is not argparse.SUPPRESS \
            and not isinstance(action.default, bool)
        if shown and "default" not in text and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    from safe_gym.estimators import METHODS

    parser = _Parser(prog="safe-gym", description="Reachability certificates and safety "
                                     "filters for black-box Gymnasium environments.", formatter_class=_Help)
    parser.add_argument("--version", action="version", version=f"safe-gym {__version__}")
    parser.add_argument("--debug", dest="debug_anywhere", action="store_true",
                        help="show the full traceback of an error (also after the command)")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{certify,evaluate,verify,train,demo,check}",
                                parser_class=_Parser)

    def command(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, description=help, parents=[common], formatter_class=_Help)

    _certify(command("certify", "compute a certificate for an env"), METHODS)
    _evaluate(command("evaluate", "filtered vs unfiltered rollouts of an agent"))
    _verify(command("verify", "conformal verification: the threshold delta and the verified BRT volume"))
    _train(command("train", "train an SB3 agent through the filter (the training recipe) and save it"))
    p = command("demo", "the bicycle end to end on a small grid: certify, evaluate, plot, report")
    p.add_argument("-o", "--out", "--output", dest="out", default="safe-gym-demo",
                   help="output folder (report.md, PNGs, the certificate)")
    p.add_argument("--grid", type=integer(3), nargs=5, default=None,
                   help="nodes per state axis (default: the env's grid_shape, 21 21 11 21 7)")
    p.add_argument("--episodes", type=integer(1), default=50, help="episodes per agent and filter setting")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of the certificate and the episodes")
    p = command("check", "black-box Hamiltonian estimators against an env's white-box model")
    p.add_argument("--env", default="bicycle", help="env id or alias")
    p.add_argument("--env-kwargs", help='JSON keyword arguments for gym.make (default for the bicycle: '
                   '{"envelope": "paper"}, the system its white-box model describes)')
    p.add_argument("--pairs", type=integer(1), default=10_000, help="random (state, costate) pairs")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of the pairs")
    return parser


def _certify(p: argparse.ArgumentParser, methods) -> None:
    p.add_argument("env", help="env id or alias (bicycle, slipcar, quadruped)")
    p.add_argument("--method", default="ham-ca", choices=sorted(methods), help="Hamiltonian estimator")
    p.add_argument("--solver", default="grid", choices=["grid", "deepreach"], help="HJ solver")
    p.add_argument("--grid", type=integer(3), nargs="+", help="nodes per state axis (default: the env's)")
    p.add_argument("--horizon", type=real(0, open_ends=True), help="seconds (default: the env's)")
    p.add_argument("--accuracy", default="high", choices=["low", "medium", "high", "very_high"],
                   help="grid solver: spatial and temporal order")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of every random draw")
    p.add_argument("--checkpoint", help="file for the solve's checkpoint (resumes if present)")
    p.add_argument("--compile", dest="compile", action="store_true", default=None,
                   help="force torch.compile (default: on large grids)")
    p.add_argument("--no-compile", dest="compile", action="store_false", help="force eager")
    p.add_argument("--env-kwargs", help="JSON keyword arguments for gym.make")
    p.add_argument("--states", type=integer(1), help="ham-nn: states to label (default 500000)")
    p.add_argument("--controls", type=integer(1), help="ham-nn: controls per state (default 10000)")
    p.add_argument("--epochs", type=integer(1), help="ham-nn: H_nu's training epochs (default 100)")
    p.add_argument("--augment-rounds", type=integer(0), default=1, help="ham-nn: Remark 1's rounds")
    p.add_argument("--work-dir", help="ham-nn: data and checkpoints; a rerun with it resumes")
    p.add_argument("--control-grid", type=integer(2), help="ham-nn: u_psi classifies over an n-per-axis control "
                   "grid (default: a regression)")
    p.add_argument("--control-data", choices=["dataset", "gradients"],
                   help="ham-nn: u_psi learns on H_nu's data (default) or at the solved value's gradients")
    p.add_argument("--margin", type=real(0), help="ham-nn: solve with H_nu - margin |p|, a conservative shift "
                   "(default 0)")
    p.add_argument("--calibrated-margin", type=real(0), help="ham-nn: solve with H_nu - sum_i c_i |p_i|, c = this "
                   "factor x the per-coordinate bound of 99.9%% of H_nu's held-out overestimates (not with --margin)")
    p.add_argument("--iterations", type=integer(1), help="deepreach: training iterations (default 101000; the "
                   "first 1000 or a tenth at tau = 0, the rest under the curriculum)")
    p.add_argument("--width", type=integer(1), help="deepreach: SIREN width (default 256)")
    p.add_argument("--points", type=integer(1), help="deepreach: states per iteration (default 10000)")
    p.add_argument("--widen", type=real(0), nargs="+", metavar="W", help="deepreach: train on the box extended by "
                   "W_i past both faces of coordinate i (0 on periodic ones), half of each iteration's states in "
                   "the env's box; the certificate keeps the env's box (default: the env's box)")
    p.add_argument("--objective", choices=("hjb", "fvi", "dfvi"), help="deepreach: what the network is fitted to: "
                   "the HJB variational inequality (hjb, default), or the paper's baselines, fitted value "
                   "iteration (fvi) and its discounted form (dfvi), over a 6 x 6 control grid")
    p.add_argument("--no-verify", dest="verify", action="store_false", default="auto",
                   help="leave the certificate unverified (default: verified where cheap, the bicycle's "
                   "30,000 rollouts; else run safe-gym verify)")
    p.add_argument("-o", "--output", required=True, help="certificate folder to write (checked before computing)")
    p.add_argument("--overwrite", action="store_true", help="replace a certificate already at -o (never "
                   "anything else)")


def _evaluate(p: argparse.ArgumentParser) -> None:
    p.add_argument("env", help="env id or alias")
    p.add_argument("--certificate", required=True, help="certificate folder")
    p.add_argument("--agent", default="random", help="random, goal, or [ppo:|sac:...]model.zip (an SB3 file is "
                   "loaded by SB3 and can run code: use only your own)")
    p.add_argument("--episodes", type=integer(1), default=100, help="episodes per row")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of the first episode")
    p.add_argument("--threshold", type=real(), help="the filter's threshold (default: the certificate's verified "
                   "delta)")
    p.add_argument("--max-steps", type=integer(1), help="cut each episode there (default: the env's time limit)")
    p.add_argument("--format", default="markdown", choices=["markdown", "csv", "json"], help="table format")
    p.add_argument("--env-kwargs", help="JSON keyword arguments for gym.make")


def _train(p: argparse.ArgumentParser) -> None:
    p.add_argument("env", help="env id or alias")
    p.add_argument("--certificate", help="certificate folder (needed unless --unfiltered)")
    p.add_argument("--algo", default="ppo", choices=["ppo", "sac", "td3", "a2c"], help="SB3 algorithm, on its "
                   "default hyper-parameters")
    p.add_argument("--steps", type=integer(1), default=100_000, help="env steps to train")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of the agent")
    p.add_argument("--unfiltered", action="store_true", help="train without the filter (a baseline)")
    p.add_argument("--env-kwargs", help="JSON keyword arguments for gym.make")
    p.add_argument("-o", "--output", required=True, help="model file to write (.zip added if it has no suffix)")
    p.add_argument("--overwrite", action="store_true", help="replace a model file already at -o")


def _verify(p: argparse.ArgumentParser) -> None:
    p.add_argument("env", help="env id or alias")
    p.add_argument("--certificate", required=True, help="certificate folder")
    p.add_argument("--env-kwargs", help="JSON keyword arguments for gym.make")
    p.add_argument("--samples", type=integer(1), default=300_000, help="rollouts from uniform states of the box")
    p.add_argument("--epsilon", type=real(0, 1, open_ends=True), nargs="+", default=[1e-2, 1e-3],
                   help="violation rates to certify; the threshold is the smallest one's delta")
    p.add_argument("--beta", type=real(0, 1, open_ends=True), default=1e-10, help="confidence parameter")
    p.add_argument("--rule", default="joint", choices=["joint", "conditional"], help="how violations are counted")
    p.add_argument("--hold", default="control_period", choices=["control_period", "step", "paper"],
                   help="the rollouts' safe action: held for the env's control period, recomputed every "
                        "black-box step, or re-evaluated every 2.5 ms at the time-to-go (the paper's)")
    p.add_argument("--falls", default="violation", choices=["violation", "margin"],
                   help="a reported fall (the quadruped's) is unsafe whatever V, or judged by l alone")
    p.add_argument("--guard", type=integer(0), default=0, metavar="PERIODS",
                   help="verify the guarded safe policy (safe_gym.guard; envs rolled out through env copies): its "
                        "command overruled where, held PERIODS control periods, it fails (default 0: none)")
    p.add_argument("--checkpoint", metavar="FILE",
                   help="keep the rollouts in FILE as they finish (safetensors): a stopped verification resumes from "
                        "it, a finished one reads them back; a file from other settings is refused")
    p.add_argument("--grid-policy", type=integer(2), metavar="NODES",
                   help="verify the value with another safe policy: the black-box argmax over NODES per "
                        "control axis (Certificate.with_policy('grid')); needs -o")
    p.add_argument("--seed", type=integer(0), default=0, help="seed of the sampled states")
    p.add_argument("-o", "--output", help="certificate folder to write (default: the input, replaced crash-safely)")
    p.add_argument("--overwrite", action="store_true", help="replace a certificate already at -o (never "
                   "anything else)")
