"""The safety filter on its defaults, as a user meets it.

1. Bicycle: ``compute_certificate(env)`` with nothing else (its 11^5 grid, verified with
   30,000 rollouts), ``SafetyFilterWrapper(env, cert)`` with nothing else.
   - A uniform random agent from 1,000 states uniform in the box that the filter calls
     safe (V >= the threshold), 200 steps each: failures unfiltered and filtered.
   - Pursuit agents that ignore the obstacle (the env's goal seeker at 2 m/s, and the same
     law at 4 m/s) from the env's own random starts, 30 s each: failures, goals, the time
     to the goal and interventions per step.
   - Beside the defaults: the value check (the paper's rule) and a one-period look-ahead.
   - Overhead per filtered step: passing through, intervening, the value check alone.
   - What the threshold leaves a pursuer (``feasible``): the filter keeps min(V, l) >= delta,
     so l >= delta: the car never comes nearer than 2.5 m + delta to the obstacle's centre.
     The bicycle's turning radius is L / tan(pi / 6) = 1.73 m at any speed and it cannot
     reverse, so from a start whose both full-lock turning circles come nearer than that, no
     control gets round the obstacle without crossing the filter's edge: the share of the
     env's starts (200,000 draws) with one circle clear estimates the most goals any safe
     filter can reach; and the same test where the default filter first refuses the pursuer.
2. Slip-wheel car (its default grid certificate, verified), and Gymnasium's Pendulum-v1 and
   MountainCarContinuous-v0 through ``safe_gym.adapt`` alone (the docs' ``examples/``): a random
   agent on the defaults from 1,000 states called safe.

    python bench/filter.py                     # all of it (about 40 minutes here)
    python bench/filter.py --systems overhead  # one part; the others keep their figures
    python bench/filter.py --quick             # a smoke run
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from _report import BENCH, command, machine, write

sys.path.insert(0, str(BENCH.parent))  # the repository root: examples/

import safe_gym
from envs.bicycle import OBSTACLE_RADIUS, WHEELBASE, goal_seeking_action
from safe_gym.evaluate import run_episodes
from safe_gym.filters import CertificateAction, Lookahead, NearestAdmissible, ValueCheck

PARTS = ("bicycle", "feasible", "overhead", "car", "pendulum", "mountain_car")
FILTERS = {"defaults": {}, "value check": {"admit": ValueCheck(), "intervene": CertificateAction()},
           "look-ahead, 1 period": {"admit": Lookahead(depth=1), "intervene": NearestAdmissible()}}


def safe_starts(cert, n, threshold, seed):
    """n states uniform in the certificate's box with V >= threshold."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor(cert.problem_data["state_low"], dtype=torch.float64)
    hi = torch.tensor(cert.problem_data["state_high"], dtype=torch.float64)
    out = []
    while sum(len(o) for o in out) < n:
        x = lo + (hi - lo) * torch.rand(4 * n, len(lo), generator=gen, dtype=torch.float64)
        out.append(x[cert.value(x) >= threshold])
    return torch.cat(out)[:n].numpy()


def pursuer(env, speed):
    """The goal seeker's law at ``speed`` m/s, blind to the obstacle."""
    return lambda obs: goal_seeking_action(env.unwrapped.state, env.unwrapped.goal, speed)


def pursue(env, agent, episodes, label):
    """Failures, goal rate, mean seconds to the goal (of the runs that reach it) and
    interventions per step of ``agent`` from the env's starts (seeds 0, 1, ...)."""
    failures = goals = steps = interventions = 0
    times = []
    for i in range(episodes):
        env.reset(seed=i)
        failed, n = False, 0
        while True:
            *_, terminated, truncated, info = env.step(agent(None))
            n += 1
            failed |= bool(info["failure"])
            interventions += int(info.get("safety", {}).get("intervened", False))
            if terminated or truncated:
                break
        failures, steps = failures + failed, steps + n
        if info["goal_reached"]:
            goals += 1
            times.append(n * env.unwrapped.dt)
    return {"label": label, "episodes": episodes, "failures": failures, "goal_rate": goals / episodes,
            "goal_seconds": float(np.mean(times)) if times else None, "interventions_per_step": interventions / steps,
            "steps": steps}


def circle_clear(x, y, heading, clearance: float) -> np.ndarray:
    """Whether one of the two full-lock turning circles through (x, y) at ``heading`` keeps
    2.5 m + ``clearance`` from the obstacle's centre (arrays; the steering's ramp is left out)."""
    radius = WHEELBASE / np.tan(np.pi / 6)
    clear = np.zeros(np.shape(x), dtype=bool)
    for side in (1.0, -1.0):
        cx, cy = x - side * radius * np.sin(heading), y + side * radius * np.cos(heading)
        clear |= np.hypot(cx, cy) - radius >= OBSTACLE_RADIUS + clearance
    return clear


def feasible_share(clearance: float, draws: int = 200_000, seed: int = 0) -> float:
    """The share of the env's starts from which a full-lock turning circle keeps 2.5 m +
    ``clearance`` from the obstacle's centre (an upper bound on the goals of any safe filter)."""
    rng = np.random.default_rng(seed)  # the env's start distribution (BicycleEnv.reset)
    x, y = rng.uniform(-4.5, -3.5, draws), rng.uniform(-1.5, 1.5, draws)
    heading = rng.uniform(-np.pi / 8, np.pi / 8, draws)
    return float(circle_clear(x, y, heading, clearance).mean())


def first_refusals(episodes: int) -> dict:
    """The same circle test where the generic rules (``Lookahead()``, ``NearestAdmissible()``:
    an env without a preset) first refuse the 2 m/s pursuer: a least-restrictive filter lets the
    agent through until then, so a start with no clear circle there has no way round left for
    any filter that acts no earlier (a later refusal, of a less cautious admission rule, leaves less)."""
    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.compute_certificate(env, progress=False)
    filtered = safe_gym.SafetyFilterWrapper(env, cert, admit=Lookahead(), intervene=NearestAdmissible())
    states = []
    for i in range(episodes):
        filtered.reset(seed=i)
        for _ in range(600):
            before = env.unwrapped.state.copy()
            *_, terminated, truncated, info = filtered.step(goal_seeking_action(before, env.unwrapped.goal))
            if info["safety"]["intervened"] or terminated or truncated:
                break
        if info["safety"]["intervened"]:
            states.append(before)
    x = np.array(states).reshape(-1, 5)
    clear = circle_clear(x[:, 0], x[:, 1], x[:, 3], filtered.threshold)
    return {"episodes": episodes, "refused": len(x), "clear": int(clear.sum()), "threshold": filtered.threshold,
            "grid": list(cert.provenance["grid_shape"])}


def feasible(thresholds: dict, episodes: int) -> dict:
    rows = [{"clearance": c, "source": source, "share": feasible_share(c)} for source, c in thresholds.items()]
    return {"rows": rows, "first_refusals": first_refusals(episodes), "command": command(), "date": machine()["date"]}


def overhead(steps=400, rounds=7):
    """Extra microseconds per step of the filter: passing through and intervening on the
    defaults, and the value check alone passing through. Each step starts from the same state
    (a reset, timed alike in every run), so the filter's decision stays what the case says;
    plain and filtered steps alternate in rounds, and each keeps its fastest round (the least
    disturbed by whatever else the machine runs)."""
    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.compute_certificate(env, progress=False)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-2, 2, size=(steps, 2)).astype(np.float32)
    far, near = [-4.5, 4.5, 0.5, 0.0, 0.0], [-3.2, 0.0, 3.0, 0.0, 0.0]
    cases = {"pass_through": (far, actions, {}),
             "intervening": (near, np.tile(np.float32([[2.0, 0.0]]), (steps, 1)), {}),
             "value_check": (far, actions, FILTERS["value check"])}
    out = {}
    for case, (state, acts, rules) in cases.items():
        plain = gym.make("safe_gym/Bicycle-v0").unwrapped
        filtered = safe_gym.SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0").unwrapped, cert, **rules)
        best = {"plain": np.inf, "filtered": np.inf}
        for _ in range(rounds):
            for name, env_ in (("plain", plain), ("filtered", filtered)):
                start, acted = time.perf_counter(), 0
                for a in acts:
                    env_.reset(options={"state": state})
                    acted += bool(env_.step(a)[4].get("safety", {}).get("intervened"))
                best[name] = min(best[name], (time.perf_counter() - start) / steps)
        out[case] = {"us": (best["filtered"] - best["plain"]) * 1e6, "plain_step_us": best["plain"] * 1e6,
                     "intervened_share": acted / steps}
        print(case, out[case], flush=True)
    return {"command": command(), "date": machine()["date"], **out}


def bicycle(episodes, pursuit_episodes):
    env = gym.make("safe_gym/Bicycle-v0")
    start = time.perf_counter()
    cert = safe_gym.compute_certificate(env, progress=False)
    certify_s = time.perf_counter() - start
    starts = safe_starts(cert, episodes, cert.threshold, seed=1)
    rows = [run_episodes(env, "random", episodes, 0, "random, unfiltered", starts)]
    for name, rules in FILTERS.items():
        rows.append(run_episodes(safe_gym.SafetyFilterWrapper(env, cert, **rules), "random", episodes, 0,
                                 f"random, filtered ({name})", starts))
        print(rows[-1], flush=True)
    long = gym.make("safe_gym/Bicycle-v0", max_episode_steps=600)  # 30 s
    pursuit = []
    for speed in (2.0, 4.0):
        for name, rules in [("unfiltered", None), *FILTERS.items()]:
            env_ = long if rules is None else safe_gym.SafetyFilterWrapper(long, cert, **rules)
            label = f"pursuit at {speed:g} m/s, {'unfiltered' if rules is None else f'filtered ({name})'}"
            pursuit.append(pursue(env_, pursuer(long, speed), pursuit_episodes, label))
            print(pursuit[-1], flush=True)
    info = cert.provenance["verification"]
    return {"certify_seconds": certify_s, "threshold": cert.threshold, "grid": cert.provenance["grid_shape"],
            "verification": info, "random": [r.__dict__ for r in rows], "pursuit": pursuit,
            "command": command(), "date": machine()["date"]}


# Third-party envs through safe_gym.adapt alone: the docs' examples (examples/), at their grids.
ADAPTED = {"pendulum": ("examples.pendulum", (61, 61)), "mountain_car": ("examples.mountain_car", (91, 71))}


def other_systems(episodes, names):
    """A random agent on the defaults from ``episodes`` states the filter calls safe."""
    out = {}
    if "car" in names:
        env = gym.make("safe_gym/SlipCar-v0")
        start = time.perf_counter()
        cert = safe_gym.compute_certificate(env, progress=False)
        out["car"] = _random_rows(env, cert, episodes, time.perf_counter() - start)
    for name, (module, grid) in ADAPTED.items():
        if name in names:
            example = importlib.import_module(module)
            env = example.make_env()
            start = time.perf_counter()
            cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver(grid), verify=True, progress=False)
            out[name] = _random_rows(env, cert, episodes, time.perf_counter() - start)
    return out


def _random_rows(env, cert, episodes, seconds):
    """A random agent through the filter on its defaults (an adapted env's own preset included)."""
    starts = cert.safe_states(episodes, seed=1)
    filtered = safe_gym.SafetyFilterWrapper(env, cert)
    own = getattr(env.unwrapped, "filter_preset", None)
    label = f"random, filtered ({'defaults: the env' + chr(39) + 's preset' if own else 'defaults'})"
    rules = f"{filtered.admit!r}, {filtered.intervene!r}"
    rows = [run_episodes(filtered, "random", episodes, 0, label, starts, max_steps=200)]
    print(rows[-1], flush=True)
    return {"certify_seconds": seconds, "threshold": cert.threshold, "grid": cert.provenance["grid_shape"],
            "rows": [r.__dict__ for r in rows], "rules": rules, "command": command(), "date": machine()["date"]}


def markdown(result) -> str:
    info = result["machine"]
    b = result.get("bicycle")
    lines = ["## The safety filter on its defaults", "",
             f"On {info['cpu']}, {info['cores']} cores, torch {info['torch']}; each part names the command that made "
             "it (`python bench/filter.py` runs them all)."]
    if b:
        ver = {r["epsilon"]: r for r in b["verification"]["results"]}
        grid = "x".join(map(str, b["grid"]))
        n = b["verification"]["n_samples"]
        lines += ["", f"`{b['command']}`, {b['date']}. Bicycle: `compute_certificate(env)` on its defaults: "
                  f"Ham-CA on the {grid} grid, verified with "
                  f"{n:,} rollouts ({b['certify_seconds']:.0f} s in all): threshold delta(1e-3) = "
                  f"{b['threshold']:.3g}, mu = {ver[1e-3]['mu']:.1f} %. "
                  "`SafetyFilterWrapper(env, cert)` (defaults: the bicycle's preset, a 2-period look-ahead "
                  "that also keeps a full-lock turn open for the next 2 m "
                  "and turns before it brakes, docs/filter.md) beside the value check (the paper's rule, the "
                  "certificate's action) and a 1-period look-ahead with the nearest admissible action.", "",
                  f"Random agent, {b['random'][0]['episodes']:,} starts uniform in the box with V >= delta, at most "
                  "200 steps of 0.05 s:", "",
                  "| filter | failures | interventions / step | mean return |", "|---|---|---|---|"]
        lines += [f"| {r['label']} | {r['failures']} | {r['interventions_per_step']:.3f} | {r['mean_return']:.2f} |"
                  for r in b["random"]]
        lines += ["", "Pursuit agents blind to the obstacle (the env's goal-seeking law), "
                  f"{b['pursuit'][0]['episodes']} episodes each from the env's own starts, 30 s at most:", "",
                  "| agent, filter | failures | goals | time to goal (s) | interventions / step |",
                  "|---|---|---|---|---|"]
        lines += [f"| {p['label']} | {p['failures']} | {p['goal_rate']:.0%} | "
                  f"{'' if p['goal_seconds'] is None else format(p['goal_seconds'], '.1f')} | "
                  f"{p['interventions_per_step']:.3f} |" for p in b["pursuit"]]
    f = result.get("feasible")
    if f:
        lines += ["", f"`{f['command']}`, {f['date']}. What the threshold leaves a pursuer: the filter "
                  "keeps l >= delta, so the car stays 2.5 m + delta from the obstacle's centre; with a 1.73 m "
                  "turning radius at any speed and no reverse gear, the share of the env's starts (200,000 draws) "
                  "with a full-lock turning circle clear of that estimates the most goals *any* safe filter can "
                  "reach (a turning-circle argument: the steering's ramp from 0, which lowers it, is left out):", "",
                  "| clearance kept | from | starts that can get round at all |", "|---|---|---|"]
        lines += [f"| {r['clearance']:.3g} m | {r['source']} | {r['share']:.1%} |" for r in f["rows"]]
        r = f.get("first_refusals")
        if r:
            lines += ["", f"The same test where the generic rules ({'x'.join(map(str, r['grid']))}, delta "
                      f"{r['threshold']:.3g}) first refuses the 2 m/s pursuer, the state before that step: "
                      f"{r['refused']} of {r['episodes']} episodes are refused, and from **{r['clear']}** of those "
                      "states a full-lock circle still clears the obstacle by delta (an upper bound). A "
                      "least-restrictive filter lets an obstacle-blind agent through until then, and from the others "
                      "no filter can take it round: a pursuer's goals need a filter that steers before safety "
                      "requires it, which a least-restrictive one does not (the bicycle's preset does: "
                      "bench/results/pursuit_liveness.md)."]
    o = result.get("overhead")
    if o:
        lines += ["", f"`{o['command']}`, {o['date']}. Overhead per filtered step on the bicycle (filtered minus "
                  f"plain step of {o['pass_through']['plain_step_us']:.0f} us; the fastest of 7 alternating rounds "
                  f"of 400 steps): on the defaults passing through **{o['pass_through']['us']:.0f} us**, intervening "
                  f"**{o['intervening']['us']:.0f} us** (on {o['intervening']['intervened_share']:.0%} of its steps); "
                  f"the value check alone, passing through, **{o['value_check']['us']:.0f} us**."]
    for name, label in (("car", "Slip-wheel car (its default 11^6 grid, Ham-CA, verified)"),
                        ("pendulum", "Pendulum-v1 through `safe_gym.adapt` alone (`examples/pendulum.py`: 61x61 "
                         "grid, |theta| < 2 rad)"),
                        ("mountain_car", "MountainCarContinuous-v0 through `safe_gym.adapt` alone "
                         "(`examples/mountain_car.py`: 91x71 grid, position > -1.1, |velocity| < 0.05)")):
        if name in result:
            r = result[name]
            row = r["rows"][0]
            lines += ["", f"`{r['command']}`, {r['date']}. {label}: threshold {r['threshold']:.3g}; a random "
                      f"agent through `{r['rules']}` from "
                      f"{row['episodes']:,} starts with V >= delta, 200 steps: **{row['failures']} failures**, "
                      f"{row['interventions_per_step']:.3f} interventions per step ({r['certify_seconds']:.0f} s to "
                      "certify)."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--pursuit-episodes", type=int, default=100)
    ap.add_argument("--systems", nargs="+", choices=PARTS, default=list(PARTS),
                    help="the parts to run; the others keep their last figures (bench/results/filter.json)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--delta", nargs=2, action="append", metavar=("GRID", "DELTA"), default=[],
                    help="feasible: also the clearance of a certificate verified elsewhere (its grid and delta)")
    args = ap.parse_args()
    args.delta = {grid: float(delta) for grid, delta in args.delta}
    if args.quick:
        args.episodes, args.pursuit_episodes = 10, 3
    torch.set_num_threads(1)
    kept = BENCH / "results" / "filter.json"
    result = json.loads(kept.read_text()) if kept.exists() and not args.quick else {}
    result = {k: v for k, v in result.items() if k in PARTS}  # a part not run keeps its last figures
    result["machine"] = machine()
    if "bicycle" in args.systems:
        result["bicycle"] = bicycle(args.episodes, args.pursuit_episodes)
    if "feasible" in args.systems:
        measured = {"the true obstacle": 0.0, "0.1 m": 0.1, "0.2 m": 0.2}
        if "bicycle" in result:
            measured[f"delta(1e-3) of the default certificate ({'x'.join(map(str, result['bicycle']['grid']))})"] = \
                result["bicycle"]["threshold"]
        measured.update({f"delta(1e-3) on {k}": v for k, v in args.delta.items()})
        result["feasible"] = feasible(measured, args.pursuit_episodes)
    if "overhead" in args.systems:
        result["overhead"] = overhead()
    result.update(other_systems(args.episodes, args.systems))
    text = markdown(result)
    print(text)
    if not args.quick:
        write("filter", result, text)


if __name__ == "__main__":
    main()
