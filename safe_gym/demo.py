"""``safe-gym demo``: the bicycle end to end, small enough for a laptop in minutes."""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym

from safe_gym.certificate import Certificate
from safe_gym.evaluate import Evaluation, as_policy, evaluate
from safe_gym.filter import SafetyFilterWrapper
from safe_gym.pipeline import compute_certificate
from safe_gym.plots import brt_slice, rollout


def run_demo(out: Path, grid_shape=(21, 21, 11, 21, 7), episodes: int = 50, seed: int = 0) -> Evaluation:
    """Certify the bicycle with Ham-CA, evaluate a random and a goal-seeking agent with and
    without the filter (both modes), write report.md, a BRT slice PNG and the certificate."""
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
        for mode in ("value", "lookahead"):
            table = evaluate(env, agent, episodes, seed, certificate=cert, mode=mode, label=agent)
            rows += table.rows if mode == "value" else table.rows[1:]
    evaluation = Evaluation(rows)
    start_state = [-4.0, 0.3, 2.0, 0.0, 0.0]
    goal = as_policy("goal", env)
    trajectories = [(*rollout(env, goal, start_state), "goal-seeking, unfiltered")]
    for mode in ("value", "lookahead"):
        filtered = SafetyFilterWrapper(env, cert, mode=mode)
        trajectories.append((*rollout(filtered, goal, start_state), f"goal-seeking, filtered ({mode})"))
    brt_slice(cert, start_state, trajectories=trajectories, path=out / "brt_slice.png",
              title="Bicycle BRT at v = 2 m/s, heading 0, steering 0")
    report = "\n".join([
        "# safe-gym demo: the bicycle",
        "",
        f"Certificate: Ham-CA from black-box queries, grid {list(grid_shape)}, horizon 2 s, "
        f"computed in {certify_s:.0f} s; threshold {cert.threshold:g}. Saved in `bicycle.cert/`.",
        "",
        f"{episodes} episodes per row from the env's start distribution, the same seeds in every row. "
        "`value`: intervene when V(x) < threshold; `lookahead`: when V of the state one control period "
        "ahead under the agent's action would be.",
        "",
        evaluation.to_markdown(),
        "",
        "![BRT slice](brt_slice.png)",
        "",
    ])
    (out / "report.md").write_text(report)
    print(evaluation.to_markdown())
    print(f"\nreport: {out / 'report.md'}, plot: {out / 'brt_slice.png'}")
    return evaluation


__all__ = ["run_demo"]
