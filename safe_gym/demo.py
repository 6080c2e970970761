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
from safe_gym.solvers import GridSolver

DEMO_FILES = {"report.md", "brt_slice.png", "bicycle.cert"}


def check_demo_folder(out: Path) -> None:
    """Raise FileExistsError unless ``out`` is absent, an empty folder, or an earlier demo's."""
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"{out} is a file: the demo writes a folder; choose another -o")
    names = {p.name for p in out.iterdir()}
    report = out / "report.md"
    earlier = report.is_file() and report.read_text(errors="replace").startswith("# safe-gym demo")
    if names and not (earlier and names <= DEMO_FILES):
        raise FileExistsError(f"{out} holds files that are not an earlier demo's ({', '.join(sorted(names)[:3])}"
                              f"{', ...' if len(names) > 3 else ''}): nothing of yours is overwritten; choose "
                              "another -o")


def run_demo(out: Path, grid_shape=None, episodes: int = 50, seed: int = 0) -> Evaluation:
    """Certify the bicycle with Ham-CA (verified: the filter's threshold is its delta), evaluate a
    random and a goal-seeking agent without and with the filter on its defaults, write report.md,
    a BRT slice PNG and the certificate into ``out``: a new or empty folder, or the output of an
    earlier demo (checked before the work, so nothing of the user's is overwritten)."""
    check_demo_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make("safe_gym/Bicycle-v0")
    start = time.perf_counter()
    grid_shape, samples = tuple(grid_shape or env.unwrapped.grid_shape), env.unwrapped.verify_samples
    print(f"certifying safe_gym/Bicycle-v0 with Ham-CA on a {'x'.join(map(str, grid_shape))} grid, then verifying "
          f"it with {samples:,} rollouts ...", flush=True)
    cert = compute_certificate(env, "ham-ca", GridSolver(grid_shape), seed=seed)
    certify_s = time.perf_counter() - start
    cert.save(out / "bicycle.cert", overwrite=True)  # the demo's own folder
    cert = Certificate.load(out / "bicycle.cert", env=env)
    rows = []
    for agent in ("random", "goal"):
        rows.append(run_episodes(env, agent, episodes, seed, f"{agent} unfiltered"))
        _progress(rows[-1])
        rows.append(run_episodes(SafetyFilterWrapper(env, cert), agent, episodes, seed, f"{agent} filtered"))
        _progress(rows[-1])
    evaluation = Evaluation(rows)
    start_state = [-4.0, 0.3, 2.0, 0.0, 0.0]
    goal = as_policy("goal", env)
    trajectories = [(*rollout(env, goal, start_state), "goal-seeking, unfiltered"),
                    (*rollout(SafetyFilterWrapper(env, cert), goal, start_state), "goal-seeking, filtered")]
    brt_slice(cert, start_state, trajectories=trajectories, path=out / "brt_slice.png",
              title="Bicycle BRT at v = 2 m/s, heading 0, steering 0")
    report = "\n".join([
        "# safe-gym demo: the bicycle",
        "",
        f"Certificate: Ham-CA from black-box queries, grid {list(grid_shape)}, horizon 2 s, verified with "
        f"{samples:,} rollouts (delta = {cert.threshold:.3g} at epsilon {cert.epsilon:g}), computed in "
        f"{certify_s:.0f} s. Saved in `bicycle.cert/`.",
        "",
        f"{episodes} episodes per row from the env's start distribution (west of the obstacle), the same seeds in "
        "every row; the filter on its defaults, the bicycle's preset: it admits the agent's action when the "
        "states a control period ahead and two after keep V at the verified threshold and a full-lock turn "
        "held for the next 2 m still would, and otherwise applies the admissible action nearest to the "
        "agent's, turning before braking. The goal-seeking agent ignores the obstacle, which sits between "
        "it and the goal.",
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


__all__ = ["run_demo"]
