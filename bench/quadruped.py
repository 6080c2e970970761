"""Table I's quadruped row on this machine, and the filter demo.

For Ham-NN (the six commands) and Ham-CA (the four corner commands): learn the
Hamiltonian from visited states of `safe_gym/Quadruped-v0` and their six-command
branches, solve with DeepReach on x_c (8-D, horizon of the env), verify with
conformal prediction through env rollouts (eps = 1e-2, 1e-3, beta = 1e-10; a
fall counts as a violation, and a second verification judges falls by l alone,
the paper's failure set), and report mu_eps beside the paper's row. Then the
filter demo: the PD goal seeker through the obstacle field (FIELD) from random
starts outside the verified BRT, with and without the SafetyFilterWrapper at
delta(eps = 1e-3) (and at delta(1e-3) with falls judged by l, and at delta(1e-2)):
failures, goal rate, time to goal, and a trajectory plot. Verified certificates left in --work-dir are reused.
``--filter-mode lookahead`` filters by a look-ahead through env copies from the full state
(``--lookahead-depth`` periods, held continuations by default; its own RESULTS section).

    python bench/quadruped.py              # the defaults below (hours on 2 cores)
    python bench/quadruped.py --iterations 8000 --samples 40000   # the sizes of the run in RESULTS.md
    python bench/quadruped.py --quick      # a smoke run

On two cores the methods can certify side by side, one process each over one
work dir (``--certify-only --threads 1 --methods ham-ca`` beside the same with
ham-nn); a last run over that work dir reuses both and runs the demo, or, with ``--table``,
writes Table I's quadruped page (``quadruped_table``) from the methods certified there:

    python bench/quadruped.py --iterations 8000 --samples 40000 --work-dir runs/qt --guard 10 \
        --methods ham-nn ham-ca fvi dfvi mb --table
"""

from __future__ import annotations

import argparse
import json
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from _report import BENCH, add_device, command, machine, write

import safe_gym
from envs.quadruped.env import FIELD, FIELD_GOAL, OBSTACLE_RADIUS, failure_margin, obstacle_frame_state
from envs.quadruped.policy import TRAVEL_POLICY_FILE
from reach.deepreach import DeepReachSettings
from reach.ensemble import EnsembleSettings
from reach.ham_nn import HamNNSettings
from reach.training import FitSettings
from safe_gym.filters import CertificateAction, Lookahead, PreferredHold, SafestHold, ValueCheck
from safe_gym.rollout_log import seconds_in
from safe_gym.verification import FALLS, VerifySettings, rollout_samples, verify

PAPER = {"ham-nn": {"mu_1e-2": 6.87, "mu_1e-3": 8.36, "hours": 2.5},
         "ham-ca": {"mu_1e-2": 16.96, "mu_1e-3": 34.01, "hours": 2.0},
         "fvi": {"mu_1e-2": 14.51, "mu_1e-3": 34.29, "hours": 7.0},
         "dfvi": {"mu_1e-2": 12.27, "mu_1e-3": 30.82, "hours": 7.0},
         "mb": {"mu_1e-2": 11.03, "mu_1e-3": 17.50, "hours": 3.0}}
METHODS = tuple(PAPER)
# MB on the quadruped (METHOD.md 7.2): 5 control-affine nets of width 128, the disturbance 3 sigma.
QUADRUPED_MB = EnsembleSettings(width=128, disturbance=3.0)


def method_parts(method: str, dr: DeepReachSettings, hs: HamNNSettings) -> tuple:
    """(estimator, DeepReach settings) of a Table I row: FVI and D-FVI fit the value to the
    recorded commands' Bellman target (no gradient penalty: it is a term of the HJB residual)
    with Ham-CA's corners as the policy; MB its ensemble's robust Hamiltonian."""
    if method in ("fvi", "dfvi"):
        return safe_gym.HamCA(settings=hs), replace(dr, objective=method, gradient_penalty=None)
    if method == "mb":
        return safe_gym.ModelBased(QUADRUPED_MB), dr
    return (safe_gym.HamNN(hs) if method == "ham-nn" else safe_gym.HamCA(settings=hs)), dr
EPSILONS = (1e-2, 1e-3)
# x_c = (p_x, p_y, yaw, v_x, v_y, yaw rate, z_1, z_2). Under the six commands the learned flows point both
# ways along v_y, the yaw rate and z at most states (they swing with the gait), and without a penalty
# DeepReach's value came out as V = l, a spurious solution carried by steep gradients there
# (reach.deepreach.DeepReachSettings.gradient_penalty; docs/quadruped.md).
FAST_PENALTY = (0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0)
# --outside positions-pass: x_c's positions pass where they leave the box (more than 1.5 m from the
# obstacle's surface), the rest (yaw wraps; the speeds and z, which the walking overshoots) clip.
POSITIONS_PASS = ("pass", "pass", "clip", "clip", "clip", "clip", "clip", "clip")


def certify(env, method: str, dr: DeepReachSettings, hs: HamNNSettings, samples: int, beta: float,
            work: Path, guard: int = 0, device: str = "cpu") -> tuple:
    """Certify and verify, or load the verified certificates an earlier run left in ``work``:
    one with falls as violations, a copy with falls judged by l alone (the paper's failure
    set), both from the same rollouts, kept as they finish in ``<cert>-rollouts.safetensors``
    (a stopped run resumes there). ``guard`` > 0: the rollouts' safe policy is guarded
    (``safe_gym.guard``), and the verified files are named for it; the unverified
    certificate is the same."""
    path, by_l_path = cert_paths(work, method, guard)
    estimator, dr = method_parts(method, dr, hs)
    hs = None if method == "mb" else hs  # MB fits no Ham-NN settings of its own
    cert, by_l = (load_verified(p, env, samples, beta, dr, hs, guard) for p in (path, by_l_path))
    if cert is None or by_l is None:
        made = work / f"{method}-unverified.cert"
        if made.exists():
            cert = _made_with(safe_gym.Certificate.load(made, env=env), dr, hs, made)
        else:
            cert = safe_gym.compute_certificate(env, estimator, safe_gym.DeepReachSolver(dr), work_dir=work / method,
                                                device=device)
            cert = safe_gym.Certificate.load(cert.save(made), env=env)  # as a resumed run will see it
        # One set of rollouts serves both fall rules; kept as they finish, so a stopped run resumes.
        kept = path.with_name(path.name.removesuffix(".cert") + "-rollouts.safetensors")
        values, costs, hold = rollout_samples(cert, env, VerifySettings(samples, guard=guard), falls=FALLS,
                                              checkpoint=kept)
        seconds = seconds_in(kept)  # every run's time on them
        by_l = safe_gym.Certificate.load(made, env=env)
        verified = []
        for c, rule, where in ((cert, "violation", path), (by_l, "margin", by_l_path)):
            settings = VerifySettings(samples, EPSILONS, beta, falls=rule, guard=guard)
            verified.append(verify(c, env, settings, samples=(values, costs[rule], hold), rollout_seconds=seconds))
            verified[-1].save(where, overwrite=True)
        cert, by_l = verified
    row = row_of(cert)
    row.update({f"by_l_{k}": v for k, v in row_of(by_l).items() if k.startswith(("mu_", "delta_"))})
    row["by_l_verification_seconds"] = by_l.provenance["verification"]["seconds"]
    return cert, row


def filter_rules(args, candidates, outside) -> dict:
    """The filter's rules from the command line's flags (``--preset``: none, Quadruped-v0's own)."""
    fallback = CertificateAction(guard=args.guard)
    if args.filter_mode == "value":
        return {"admit": ValueCheck(), "intervene": fallback, "outside": outside}
    admit = Lookahead(args.lookahead_depth, args.continuations, candidates=candidates or None)
    if args.prefer == "safest":
        intervene = SafestHold(commit=args.commit, fallback=fallback)
    else:
        intervene = PreferredHold(args.prefer, commit=args.commit, reentry=args.reentry, floor=args.reentry_floor,
                                  fallback=fallback)
    return {"admit": admit, "intervene": intervene, "outside": outside}


def preset_rules() -> dict:
    return safe_gym.filters.PRESETS["safe_gym/Quadruped-v0"]()


def _periods(text: str) -> int:
    """--guard's number: a whole number of control periods, 0 for none."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"a number of control periods (0 for none), got {text!r}")
    return value


def table_rows(rows: dict, paper) -> list[str]:
    """Table I's markdown: our rows (``rows``: method -> certify's row), then the paper's for ``paper``."""
    lines = ["| method | mu, eps = 1e-2 | mu, eps = 1e-3 | training (s) | verification (s) "
             "| mu, l alone: 1e-2 / 1e-3 |", "|---|---|---|---|---|---|"]
    for m, r in rows.items():
        lines.append(f"| {m} | {r['mu_0.01']:.2f} % | {r['mu_0.001']:.2f} % | {r['training_seconds']:.0f} | "
                     f"{r['verification_seconds']:.0f} | {r['by_l_mu_0.01']:.2f} % / {r['by_l_mu_0.001']:.2f} % |")
    return lines + [f"| {m}, paper (GPU) | {PAPER[m]['mu_1e-2']:.2f} % | {PAPER[m]['mu_1e-3']:.2f} % | "
                    f"{PAPER[m]['hours'] * 3600:.0f} | | |" for m in paper]


def write_table(args, dr: DeepReachSettings, rows: dict) -> None:
    """``--table``: the page quadruped_table, Table I's quadruped row for the methods certified, the
    paper's five beside them; the methods not measured named."""
    info, missing = machine(), [m for m in METHODS if m not in rows]
    lines = ["## Table I on the quadruped (the shipped travel policy, DeepReach, verified alike)", "",
             f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
             f"DeepReach SIREN 3x{args.width}, {args.points:,} points, {args.iterations:,} iterations (FVI and D-FVI "
             "without the gradient penalty, on the recorded commands' Bellman target); verification "
             f"{args.samples:,} env rollouts, beta = {args.beta:g}"
             + (f", the safe policy fall-guarded ({args.guard} periods, safe_gym.guard)" if args.guard else "")
             + ". mu = % of the box outside the verified safe set; a fall counts as a violation whatever V.", "",
             *table_rows(rows, METHODS)]
    if missing:
        lines += ["", f"Not measured at these sizes: {', '.join(missing)} (`--methods`; hours each on 2 cores)."]
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write("quadruped_table", {"machine": info, "command": command(), "deepreach": dr.__dict__, **rows,
                                  "paper": PAPER, "missing": missing}, markdown)


def cert_paths(work: Path, method: str, guard: int = 0) -> tuple[Path, Path]:
    """The verified certificate's file and its falls-by-l copy's."""
    tag = f"-guard{guard}" if guard else ""
    return work / f"{method}{tag}.cert", work / f"{method}{tag}-falls-by-l.cert"


def load_verified(path: Path, env, samples: int, beta: float, dr: DeepReachSettings, hs: HamNNSettings,
                  guard: int = 0):
    """The certificate at ``path`` if it was verified as asked (samples, beta, guard), else None
    (and the run stops if it was made with other settings: ``_made_with``)."""
    if not path.exists():
        return None
    cert = _made_with(safe_gym.Certificate.load(path, env=env), dr, hs, path)
    check = cert.provenance.get("verification", {})
    done = check.get("n_samples") == samples and cert.beta == beta and check.get("guard", 0) == guard
    return cert if done else None


def _made_with(cert, dr: DeepReachSettings, hs: HamNNSettings, path: Path):
    """``cert``, if it was made with DeepReach settings ``dr`` and Ham-NN settings ``hs`` (its
    estimator's fits); else the run stops rather than report it as this one."""
    if cert.provenance.get("deepreach") != json.loads(json.dumps(dr.__dict__)):
        raise SystemExit(f"{path} was made with other DeepReach settings: use another --work-dir")
    if hs is not None and (cert.provenance.get("ham_nn") or {}).get("settings") != json.loads(json.dumps(hs.to_json())):
        raise SystemExit(f"{path} was made with other Ham-NN settings: use another --work-dir")
    return cert


def row_of(cert) -> dict:
    """The table's figures, from what the certificate records of its making."""
    learned, check = cert.provenance["ham_nn"] or cert.provenance["mb"], cert.provenance["verification"]
    # Every clock here runs on across resumed runs: DeepReach's, the fits', and the visits' collection's
    # (its chunks keep their own; chunks from before they did count 0, and then the resumed run's own wall time).
    solve = cert.provenance["solver_info"]["seconds"]
    ensemble = learned["seconds"] if cert.method == "mb" else 0.0  # MB's five fits
    row = {"training_seconds": learned["collect_seconds"] + ensemble + learned["h_seconds"] + learned["u_seconds"]
           + solve,
           "verification_seconds": check["seconds"], "solve_seconds": solve,
           **{k: learned[k] for k in ("collect_seconds", "samples", "h_seconds", "u_seconds")}}
    for r in check["results"]:
        row[f"mu_{r['epsilon']:g}"] = r["mu"]
        row[f"delta_{r['epsilon']:g}"] = r["delta"]
    return row


def episode(env, filtered: bool, max_steps: int) -> dict:
    xs, acted = [], []
    while len(xs) < max_steps:
        action = env.unwrapped.goal_seeking_action()
        _, _, terminated, truncated, info = env.step(action)
        xs.append(env.unwrapped.state[:2].copy())
        acted.append(bool(filtered and info["safety"]["intervened"]))
        if terminated or truncated:
            break
    return {"failed": bool(info["failure"]), "fell": bool(info.get("fell")), "goal": bool(info.get("goal_reached")),
            "steps": len(xs),
            "path": np.array(xs), "acted": np.array(acted)}


def field_envs(cert) -> tuple:
    """The demo's field as (plain env, env to filter): the certificate, made for one obstacle
    at the origin, is bound to read each state in the frame of the obstacle whose box holds the robot."""
    kwargs = {**cert.provenance["env_kwargs"], "obstacles": FIELD, "goal": FIELD_GOAL}
    plain, inner = gym.make("safe_gym/Quadruped-v0", **kwargs), gym.make("safe_gym/Quadruped-v0", **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the field's env arguments differ from the certificate's on purpose
        cert.bind(inner, get_state=obstacle_frame_state, failure_margin=failure_margin)
    return plain, inner


def filter_demo(cert_path: Path, runs: int, seed: int, thresholds: dict, max_steps: int = 300,
                rules: dict | None = None, workers: int = 1) -> dict:
    """PD runs through the field, unfiltered and filtered at each threshold, from the same
    starts: the env's random starts outside the verified BRT (outside the certificate's box,
    or V > the certificate's delta, in the frame of their obstacle). ``rules``: the filter's
    (``admit``, ``intervene``, ``outside``; none: Quadruped-v0's preset). "clip" outside because
    the walking overshoots the box's speeds next to an obstacle (v_y at 43 of 932 states in an
    obstacle's position box in 20 PD runs), where "pass" let the robot through. ``workers``:
    processes the runs are spread over, each loading the certificate."""
    cert = safe_gym.Certificate.load(cert_path)
    plain, _ = field_envs(cert)
    starts, rng = [], np.random.default_rng(seed)
    for _ in range(100 * runs):  # a certificate whose delta excludes every start gets no demo
        _, info = plain.reset(seed=int(rng.integers(2 ** 31)))
        local = obstacle_frame_state(plain)
        if not cert.contains_at(local) or cert.value_at(local) > cert.threshold:
            starts.append(info["full_state"])
        if len(starts) == runs:
            break
    if not starts:
        raise RuntimeError(f"no start of 100 x {runs} drawn has V > delta = {cert.threshold:.3g}")
    runs = len(starts)
    names = ["unfiltered", *thresholds]
    options = dict(rules or {})
    parts = np.array_split(np.arange(runs), min(runs, 4 * workers))
    jobs = [(str(cert_path), thresholds.get(name), options, [starts[i] for i in part], max_steps)
            for name in names for part in parts if len(part)]
    if workers > 1:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            done = list(pool.map(_demo_runs, jobs))
    else:
        done = [_demo_runs(job) for job in jobs]
    out = {}
    for k, name in enumerate(names):
        rows = [r for part in done[k * len(done) // len(names):(k + 1) * len(done) // len(names)] for r in part]
        reached = [r["steps"] * 0.1 for r in rows if r["goal"]]
        each = np.array([clearance(r["path"]) for r in rows])  # each run's closest pass
        out[name] = {"failures": sum(r["failed"] for r in rows), "goal_rate": sum(r["goal"] for r in rows) / runs,
                     "mean_time_to_goal": float(np.mean(reached)) if reached else None,
                     "threshold": thresholds.get(name), "falls": sum(r["fell"] for r in rows),
                     "interventions": int(sum(r["acted"].sum() for r in rows)),
                     "closest": float(each.min()), "closest_p5": float(np.percentile(each, 5)),
                     "closest_median": float(np.median(each)), "runs": rows}
    return out


def clearance(path: np.ndarray) -> float:
    """The closest a path of positions [T, 2] comes to an obstacle's surface (m; < 0 inside one): min l."""
    return float(failure_margin(path, FIELD).min())


def _demo_runs(job) -> list[dict]:
    """The PD runs from ``starts``: unfiltered for threshold None, else filtered at it."""
    cert_path, threshold, rules, starts, max_steps = job
    torch.set_num_threads(1)
    cert = safe_gym.Certificate.load(cert_path)
    plain, inner = field_envs(cert)
    env = plain if threshold is None else safe_gym.SafetyFilterWrapper(
        inner, cert, threshold=threshold, get_state=obstacle_frame_state, **rules)
    rows = []
    for full in starts:
        env.reset(options={"full_state": full})
        rows.append(episode(env, threshold is not None, max_steps))
    return rows


def plot(demo: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # one window for every panel: sharex does not hold under an equal aspect (each panel
    # would move its own x range and show the shared ticks of another)
    points = np.concatenate([r["path"] for d in demo.values() for r in d["runs"][:30]]
                            + [np.array(FIELD), np.array([FIELD_GOAL])])
    low, high = points.min(axis=0) - 1.0, points.max(axis=0) + 1.0
    fig, axes = plt.subplots(len(demo), 1, figsize=(12, 3.5 * len(demo)))
    for ax, name in zip(axes, demo):
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        for c in FIELD:
            ax.add_patch(plt.Circle(c, OBSTACLE_RADIUS, color="k", alpha=0.3))
        ax.plot(*FIELD_GOAL, "g*", ms=14)
        for r in demo[name]["runs"][:30]:
            ax.plot(r["path"][:, 0], r["path"][:, 1], color="r" if r["failed"] else "b", lw=0.8)
            if r["acted"].any():
                ax.plot(r["path"][r["acted"], 0], r["path"][r["acted"], 1], "o", color="orange", ms=2)
        ax.set_title(f"{name}: {demo[name]['failures']} failures, goal rate {demo[name]['goal_rate']:.2f} "
                     "(orange: the filter acted)")
        ax.set_aspect("equal")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=20_000)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--samples", type=int, default=100_000, help="verification samples")
    ap.add_argument("--beta", type=float, default=1e-10, help="verification confidence: 1 - beta")
    ap.add_argument("--runs", type=int, default=100, help="filter demo runs")
    ap.add_argument("--work-dir", default="runs/quadruped_bench")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--outside", choices=("clip", "pass", "positions-pass"), default="clip",
                    help="the filter's rule for states outside the certificate's box (default clip; "
                         "positions-pass: pass where the position leaves it, clip where only the rest does)")
    ap.add_argument("--preset", action="store_true",
                    help="filter with Quadruped-v0's preset (safe_gym.filters.PRESETS: what SafetyFilterWrapper "
                         "applies on its defaults) instead of the flags below")
    ap.add_argument("--filter-mode", choices=("value", "lookahead"), default="value",
                    help="the filter's rule (SafetyFilterWrapper's mode; default value, the paper's)")
    ap.add_argument("--lookahead-depth", type=int, default=5, help="with --filter-mode lookahead: periods ahead")
    ap.add_argument("--continuations", choices=("any", "held"), default="held",
                    help="with --filter-mode lookahead: SafetyFilterWrapper's continuations (default held)")
    ap.add_argument("--commit", action="store_true",
                    help="with --continuations held: SafetyFilterWrapper(commit=True), an intervention's command kept "
                         "while the agent's is refused and its hold stays safe (its own RESULTS section)")
    ap.add_argument("--prefer", choices=("safest", "agent", "reward"), default="safest",
                    help="with --continuations held: which safe hold an intervention applies (SafetyFilterWrapper's "
                         "prefer; default safest)")
    ap.add_argument("--reentry", type=_periods, default=0,
                    help="with --prefer reward: SafetyFilterWrapper's reentry, periods within which a hold that dips "
                         "below the threshold must get back above it to count where the safe holds stand still "
                         "(default 0: off; its own RESULTS section)")
    ap.add_argument("--reentry-floor", type=float, default=0.0,
                    help="with --reentry: the V its plans keep above on the way (default 0)")
    ap.add_argument("--candidates", nargs="+", metavar="V,W",
                    help="with --filter-mode lookahead: the commands its look-ahead tries, as v,yaw_rate pairs "
                         "(default: the certificate's six)")
    ap.add_argument("--guard", type=_periods, default=0,
                    help="periods of the fall guard (safe_gym.guard): the verification's safe policy and the filter's "
                         "certified action overruled where their command, held that long, fails (default 0: none; "
                         "its own RESULTS section)")
    ap.add_argument("--demo-thresholds", nargs="+", choices=("1e-3", "1e-3-by-l", "1e-2"),
                    default=["1e-3", "1e-3-by-l", "1e-2"],
                    help="the filter demo's thresholds: delta(1e-3), delta(1e-3) with falls judged by l, "
                         "delta(1e-2) (default all three)")
    ap.add_argument("--demo-workers", type=int, default=2, help="processes for the filter demo's runs")
    ap.add_argument("--gradient-penalty", type=float, nargs=8, default=list(FAST_PENALTY),
                    help="DeepReach's weights on (dV/dx_i)^2 per coordinate of x_c (default: 1 on v_y, the yaw "
                         "rate, z_1, z_2; all 0 for none)")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=["ham-nn", "ham-ca"],
                    help="the certificates to make (the demo needs ham-nn): Table I's five, the baselines on "
                         "the same DeepReach budget")
    ap.add_argument("--policy", help="the low-level policy file (default: Quadruped-v0's, the shipped travel policy; "
                    "envs/quadruped/data/policy.safetensors for the walker)")
    ap.add_argument("--encoder", help="its autoencoder file (default: the shipped one); give both or neither")
    ap.add_argument("--control-data", choices=("dataset", "gradients"), default="dataset",
                    help="where u_psi learns: H_nu's random unit costates at the visited states, or the solved "
                         "value's gradients there (HamNNSettings.control_data)")
    ap.add_argument("--certify-only", action="store_true",
                    help="certify and verify --methods into --work-dir, then stop: no demo, no report")
    ap.add_argument("--table", action="store_true",
                    help="write Table I's quadruped page (quadruped_table) from --methods' verified certificates in "
                         "--work-dir (certifying those not there yet): the table alone, no filter demo")
    ap.add_argument("--quick", action="store_true")
    add_device(ap)
    args = ap.parse_args()
    if (args.policy is None) != (args.encoder is None):
        ap.error("--policy and --encoder go together: the autoencoder reads the states its policy visits")
    if (args.commit or args.prefer != "safest") and (args.filter_mode != "lookahead" or args.continuations != "held"):
        ap.error("--commit and --prefer are for --filter-mode lookahead with --continuations held")
    if args.reentry and args.prefer != "reward":
        ap.error("--reentry is for --prefer reward")
    if args.reentry_floor and not args.reentry:
        ap.error("--reentry-floor is for --reentry")
    if args.candidates and args.filter_mode != "lookahead":
        ap.error("--candidates is for --filter-mode lookahead")
    try:
        candidates = [[float(v) for v in pair.split(",")] for pair in args.candidates or []]
    except ValueError:
        ap.error(f"--candidates takes v,yaw_rate pairs, got {args.candidates}")
    if any(len(c) != 2 for c in candidates):
        ap.error(f"--candidates takes v,yaw_rate pairs, got {args.candidates}")
    if "ham-nn" not in args.methods and not args.certify_only:
        ap.error("--methods must include ham-nn: the filter demo runs on its certificate")
    if args.quick:
        # beta 0.2: 2,000 samples cannot certify eps = 1e-3 at 1e-10, and the demo needs a finite delta
        args.iterations, args.width, args.points, args.samples, args.runs, args.beta = 200, 32, 500, 2000, 3, 0.2
    torch.set_num_threads(args.threads)
    visits = {"n_chunks": 2, "runs_per_chunk": 1, "steps_per_run": 100} if args.quick else {}
    files = {"policy": args.policy, "encoder": args.encoder} if args.policy else {}
    env = gym.make("safe_gym/Quadruped-v0", **({"visits": visits} if visits else {}), **files)
    pre = min(1000, args.iterations // 10)
    dr = DeepReachSettings(width=args.width, numpoints=args.points, iterations=args.iterations, pretrain_iters=pre,
                           counter_end=args.iterations - pre, lr=1e-4, lr_decay=0.99995,
                           gradient_penalty=tuple(args.gradient_penalty) if any(args.gradient_penalty) else None)
    fit = FitSettings(epochs=5 if args.quick else 60, batch_size=1024, patience=10)
    hs = HamNNSettings(fit=fit, control_fit=fit, control_data=args.control_data)
    work = Path(args.work_dir)
    rows, certs = {}, {}
    for method in args.methods:
        certs[method], rows[method] = certify(env, method, dr, hs, args.samples, args.beta, work, args.guard,
                                              args.device)
        print(method, rows[method], flush=True)
    if args.certify_only:
        return
    if args.table:
        return write_table(args, dr, rows)
    if not np.isfinite(certs["ham-nn"].threshold):  # too few samples for eps = 1e-3 at this beta
        raise SystemExit(f"delta(1e-3) is infinite with {args.samples:,} samples at beta = {args.beta:g}: no demo")
    nn = certs["ham-nn"]
    # The third threshold: delta(1e-3) verified with falls judged by l alone (the paper's failure set).
    # A fall from a drawn state is the low-level policy's, not something V can predict, and at 1e-3
    # the falls set delta; this row shows the filter at the paper's threshold, falls still counted.
    thresholds = {"filtered, delta(1e-3)": nn.threshold, "filtered, delta(1e-3), falls by l":
                  rows["ham-nn"]["by_l_delta_0.001"], "filtered, delta(1e-2)": rows["ham-nn"]["delta_0.01"]}
    chosen = {"1e-3": "filtered, delta(1e-3)", "1e-3-by-l": "filtered, delta(1e-3), falls by l",
              "1e-2": "filtered, delta(1e-2)"}
    thresholds = {k: t for k, t in thresholds.items()
                  if np.isfinite(t) and k in {chosen[c] for c in args.demo_thresholds}}
    outside = POSITIONS_PASS if args.outside == "positions-pass" else args.outside
    rules = {} if args.preset else filter_rules(args, candidates, outside)
    options = {k: repr(v) for k, v in rules.items()} or {"preset": repr(preset_rules())}
    demo = filter_demo(cert_paths(work, "ham-nn", args.guard)[0], args.runs, seed=0, thresholds=thresholds,
                       rules=rules, workers=args.demo_workers)
    # each policy file its own section and files (quadruped_<file's stem>, a suffix per setting off its default:
    # _gradients for u_psi trained at the value's gradients, ...): RESULTS.md keeps the runs side by side
    suffixes = [("_preset", args.preset), ("_gradients", args.control_data == "gradients"),
                ("_lookahead", args.filter_mode == "lookahead"),
                ("_commit", args.commit), ("_positions_pass", args.outside == "positions-pass"),
                (f"_guard{args.guard}", args.guard), (f"_{args.prefer}", args.prefer != "safest"),
                (f"_{len(candidates)}candidates", candidates), (f"_reentry{args.reentry}", args.reentry),
                (f"_floor{args.reentry_floor:g}", args.reentry_floor)]
    section = f"quadruped_{Path(args.policy or TRAVEL_POLICY_FILE).stem}" + "".join(t for t, on in suffixes if on)
    figure = BENCH / "results" / f"{section}_filter.png"
    outside_text = f'"{outside}"' if isinstance(outside, str) else str(outside).replace("'", '"')
    if not args.quick:
        plot(demo, figure)
    info = machine()
    result = {"machine": info, "command": command(), "deepreach": dr.__dict__, **rows, "paper": PAPER,
              "filter_outside": args.outside, "filter_options": options,
              "filter": {k: {m: v for m, v in d.items() if m != "runs"} for k, d in demo.items()}}
    lines = [
        "## The quadruped (Table I's row) and its filter demo"
        + (": the shipped travel policy (the default)" if args.policy is None
           else f": policy `{args.policy}`, autoencoder `{args.encoder}`")
        + (", u_psi at the value's gradients" if args.control_data == "gradients" else "")
        + (", the filter's preset" if args.preset else "")
        + (", the look-ahead filter" if args.filter_mode == "lookahead" and not args.preset else "")
        + (" committed to its interventions" if args.commit else "")
        + (", positions passing outside the box" if args.outside == "positions-pass" else "")
        + (f", the safe policy fall-guarded ({args.guard} periods)" if args.guard else "")
        + (f", re-entry plans ({args.reentry} periods)" if args.reentry else "")
        + (f" above V = {args.reentry_floor:g}" if args.reentry_floor else ""),
        "",
        f"`{command()}` on {info['cpu']}, {info['cores']} cores, torch {info['torch']}, {info['date']}. "
        f"DeepReach SIREN 3x{args.width}, {args.points:,} points, {args.iterations:,} iterations, gradient penalty "
        f"{tuple(args.gradient_penalty)} on (dV/dx_i)^2; u_psi trained on "
        f"{'the value gradients at the visited states' if args.control_data == 'gradients' else 'random unit costates'}"
        f"; verification {args.samples:,} env rollouts, beta = {args.beta:g}"
        + (f", the safe policy guarded: u_psi's command overruled by the nearest candidate whose {args.guard}-period "
           "hold does not fail where its own does (safe_gym.guard)" if args.guard else "") + ".",
        "",
        "mu = % of the box outside the verified safe set. A fall counts as a violation whatever V (the env's "
        "failure); the last two columns verify the same certificate with a rollout that falls judged by l alone "
        "(the paper's failure set: the obstacle).",
        "",
        *table_rows(rows, rows),
    ]
    lines += ["", f"Filter demo: {args.runs} runs of the PD goal seeker through the field {list(FIELD)} to the goal "
              f"{FIELD_GOAL} (30 s at most), from the env's random starts outside the verified BRT (outside the box or "
              "V > delta(1e-3), in their obstacle's frame); the Ham-NN certificate "
              + (f"with Quadruped-v0's preset, `SafetyFilterWrapper(env, cert, get_state=obstacle_frame_state)`: "
                 f"{options['preset']}" if args.preset else
                 "in value mode" if args.filter_mode == "value" else "in look-ahead mode through env copies from "
                 f"the full state ({args.lookahead_depth} periods, continuations \"{args.continuations}\""
                 + (", commit=True" if args.commit else "")
                 + (f", prefer=\"{args.prefer}\"" if args.prefer != "safest" else "")
                 + (f", candidates {candidates}" if candidates else "")
                 + (f", reentry={args.reentry}" if args.reentry else "")
                 + (f", reentry_floor={args.reentry_floor:g}" if args.reentry_floor else "") + ")")
              + ("" if args.preset else f" with `get_state=obstacle_frame_state`, `outside={outside_text}`") + ". "
              f"Plot: `bench/results/{figure.name}`.", "",
              "| | threshold | failures (falls) | goal rate | mean time to goal (s) | filtered steps | closest to an "
              "obstacle's surface (m) | each run's closest pass: 5th percentile / median (m) |",
              "|---|---|---|---|---|---|---|---|"]
    for name, d in demo.items():
        t = d["mean_time_to_goal"]
        th = "" if d["threshold"] is None else f"{d['threshold']:.3g}"
        lines.append(f"| {name} | {th} | {d['failures']} ({d['falls']}) | {d['goal_rate']:.2f} | "
                     f"{'' if t is None else f'{t:.1f}'} | {d['interventions']} | {d['closest']:.3f} | "
                     f"{d['closest_p5']:.3f} / {d['closest_median']:.3f} |")
    markdown = "\n".join(lines)
    print(markdown)
    if not args.quick:
        write(section, result, markdown)


if __name__ == "__main__":
    main()
