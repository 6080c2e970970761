"""``safe-gym demo``: the bicycle end to end, small enough for a laptop in minutes."""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym

from safe_gym.certificate import Certificate
from safe_gym.evaluate import Evaluation, as_policy, run_episodes
from safe_gym.filter import SafetyFilterWrapper
from safe_gym.pipeline import compute_certificate
from safe_gym.plots import brt_slice, rollout

# A safety margin on V for a grid certificate: room for the grid's interpolation error
# and for holding a control over a whole period. A verified certificate's conformal
# delta takes its place. The demo shows threshold 0 beside it.
MARGIN = 0.05


def run_demo(out: Path, grid_shape=(21, 21, 11, 21, 7), episodes: int = 50, seed: int = 0,
             margin: float = MARGIN) -> Evaluation:
    """Certify the bicycle with Ham-CA, evaluate a random and a goal-seeking agent without and
    with the filter (both modes, threshold 0 and ``margin``), write report.md, a BRT slice PNG
    and the certificate."""
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make("safe_gym/Bicycle-v0")
    start = time.perf_counter()
    print(f"certifying safe_gym/Bicycle-v0 with Ham-CA on a {'x'.join(map(str, grid_shape))} grid ...", flush=True)
    cert = compute_certificate(env, method="ham-ca", grid_shape=grid_shape, seed=seed)
    certify_s = time.perf_counter() - start
    cert.save(out / "bicycle.cert")
    cert = Certificate.load(out / "bicycle.cert", env=env)
    rows = []
    for agent in ("random", "goal"):
        rows.append(run_episodes(env, agent, episodes, seed, f"{agent} unfiltered"))
        _progress(rows[-1])
        for mode in ("value", "lookahead"):
            for threshold in (0.0, margin):
                filtered = SafetyFilterWrapper(env, cert, threshold=threshold, mode=mode)
                rows.append(run_episodes(filtered, agent, episodes, seed,
                                         f"{agent} filtered ({mode}, threshold {threshold:g})"))
                _progress(rows[-1])
    evaluation = Evaluation(rows)
    start_state = [-4.0, 0.3, 2.0, 0.0, 0.0]
    goal = as_policy("goal", env)
    trajectories = [(*rollout(env, goal, start_state), "goal-seeking, unfiltered")]
    for mode in ("value", "lookahead"):
        filtered = SafetyFilterWrapper(env, cert, threshold=margin, mode=mode)
        trajectories.append((*rollout(filtered, goal, start_state), f"goal-seeking, filtered ({mode}, {margin:g})"))
    brt_slice(cert, start_state, trajectories=trajectories, path=out / "brt_slice.png",
              title="Bicycle BRT at v = 2 m/s, heading 0, steering 0")
    report = "\n".join([
        "# safe-gym demo: the bicycle",
        "",
        f"Certificate: Ham-CA from black-box queries, grid {list(grid_shape)}, horizon 2 s, "
        f"computed in {certify_s:.0f} s. Saved in `bicycle.cert/`.",
        "",
        f"{episodes} episodes per row from the env's start distribution (west of the obstacle), the same "
        "seeds in every row. `value`: intervene when V(x) < threshold (the paper's rule); `lookahead`: when "
        "V of the state one control period ahead under the agent's action would be, and then apply the "
        "control-box corner with the best V ahead. Threshold 0 trusts the "
        f"grid's value to the last digit; {margin:g} leaves a margin for its interpolation error and for "
        "holding a control for a whole period. The goal-seeking agent ignores the obstacle, which sits "
        "between it and the goal: the filter keeps it safe, it does not teach it a way round.",
        "",
        evaluation.to_markdown(),
        "",
        "![BRT slice](brt_slice.png)",
        "",
    ])
    (out / "report.md").write_text(report)
    print("\n" + evaluation.to_markdown())
    print(f"\nreport: {out / 'report.md'}, plot: {out / 'brt_slice.png'}")
    return evaluation


def _progress(row) -> None:
    print(f"  {row.label}: {row.failures}/{row.episodes} episodes failed, "
          f"{row.interventions_per_step:.2f} interventions per step", flush=True)


__all__ = ["MARGIN", "run_demo"]
