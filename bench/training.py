"""RL training under the safety filter: SB3 on its default hyper-parameters, the same budget,
unfiltered against filtered, seed by seed.

    python bench/training.py                       # bicycle, PPO, 3 seeds, 100k steps, 2 workers
    python bench/training.py --algos ppo sac --seeds 0 --steps 30000
    python bench/training.py --systems parking --algos sac --recipes unfiltered recipe --seeds 0 --steps 50000
    python bench/training.py --systems car --recipes unfiltered recipe

Recipes (the env an agent trains in; every agent is evaluated from the env's own starts):
  unfiltered  gym.make(id): failures end episodes; evaluated unfiltered, as it was trained.
  filter      SafetyFilterWrapper(env, cert) alone, the filter on its defaults.
  filter+...  the filter with pieces of safe_gym.training and safe_gym.sb3 around it: end
              (EndOnIntervention; endN: after N interventions in a row), resets (SafeResets;
              resetsN: N % of the starts spread over the safe set),
              applied (the AppliedActions callback), value (ValueObservation), shape
              (ValueShaping: V's margin as a potential; shapeN: N times as strong); "recipe" is
              the package's recipe (RECIPE below, docs/training.md).
The filtered agents are evaluated through the filter (how they are deployed), 100 episodes.

Each run is written to bench/.work/training/<run>.json when it ends, so a run that was cut
short restarts only the runs it had not finished; the table holds every finished run of the
same --steps (so `--algos sac` adds SAC's rows beside PPO's). The certificate is computed once
into bench/.work/training/: the bicycle's is the demo's (21x21x11x21x7, verified); the slip-wheel
car's is the env's own grid (11^6, verified, as bench/filter.py's); the parking lot's (highway-env,
safe_gym/Parking-v0) is bench/parking.py's grid. A goal env (the parking
lot) trains SB3's MultiInputPolicy, with HER under SAC; its goal is highway-env's is_success.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import _report
import numpy as np

WORK = Path(__file__).resolve().parent / ".work" / "training"
# name -> (env id, the certificate's grid (None: the env's own), gym.make keywords). The parking
# lot's episodes are cut to 20 s (highway-env's default is 100 s), the same for every recipe.
SYSTEMS = {"bicycle": ("safe_gym/Bicycle-v0", (21, 21, 11, 21, 7), {}),
           "car": ("safe_gym/SlipCar-v0", None, {}),
           "parking": ("safe_gym/Parking-v0", (51, 31, 24, 11), {"config": {"duration": 20}})}
RECIPE = "filter+end+resets+value"
PIECES = ("end", "resets", "applied", "value", "shape")
RECIPES = ("unfiltered", "filter", "recipe")
WINDOW = 10_000  # steps per point of the curves


def certificate_path(system: str) -> Path:
    path = WORK / f"{system}.cert"
    if not path.exists():
        import gymnasium as gym

        import safe_gym

        env_id, grid, kwargs = SYSTEMS[system]
        safe_gym.compute_certificate(gym.make(env_id, **kwargs), solver=safe_gym.GridSolver(grid),
                                     progress=False).save(path)
    return path


def make(env_id: str):
    import gymnasium as gym

    return gym.make(env_id, **next(kw for i, _, kw in SYSTEMS.values() if i == env_id))


def train_env(env_id: str, recipe: str, cert_path: Path):

    import safe_gym
    from safe_gym.training import EndOnIntervention, SafeResets, ValueObservation, ValueShaping

    env = make(env_id)
    if recipe == "unfiltered":
        return env, None
    cert = safe_gym.Certificate.load(cert_path, env=env)
    env = safe_gym.SafetyFilterWrapper(env, cert)
    ends = [p for p in pieces(recipe) if p.startswith("end")]
    if ends:
        env = EndOnIntervention(env, after=int(ends[0][3:] or 1))
    resets = [p for p in pieces(recipe) if p.startswith("resets")]
    if resets:
        env = SafeResets(env, spread=int(resets[0][6:] or 0) / 100)
    shapes = [p for p in pieces(recipe) if p.startswith("shape")]
    if shapes:
        env = ValueShaping(env, scale=int(shapes[0][5:] or 1))
    if "value" in pieces(recipe):
        env = ValueObservation(env)
    return env, cert


def deploy_env(env_id: str, recipe: str, cert_path: Path):
    """The env a trained agent is evaluated in: unfiltered as it trained, else the filter on its
    defaults (with the value observation where it trained with one), from the env's own starts."""

    import safe_gym
    from safe_gym.training import ValueObservation

    env = make(env_id)
    if recipe == "unfiltered":
        return env
    env = safe_gym.SafetyFilterWrapper(env, safe_gym.Certificate.load(cert_path, env=env))
    return ValueObservation(env) if "value" in pieces(recipe) else env


def pieces(recipe: str) -> list[str]:
    """The pieces of a recipe name ("filter+end+resets"; "recipe" is RECIPE)."""
    parts = (RECIPE if recipe == "recipe" else recipe).split("+")
    if recipe == "unfiltered":
        return []
    if parts[0] != "filter" or not {p.rstrip("0123456789") for p in parts[1:]} <= set(PIECES):
        raise argparse.ArgumentTypeError(f"a recipe is unfiltered, recipe, or filter[+{'|'.join(PIECES)}]..., "
                                         f"got {recipe!r}")
    return parts[1:]


def recipe_name(text: str) -> str:
    pieces(text)
    return text


class Tally:
    """What the curves need, counted step by step outside every other wrapper."""

    def __init__(self):
        self.failures, self.steps, self.interventions = 0, 0, 0
        self.episodes, self.goals, self.points = 0, 0, []

    def wrap(self, env):
        import gymnasium as gym

        tally = self

        class Counted(gym.Wrapper):
            def step(self, action):
                obs, reward, terminated, truncated, info = self.env.step(action)
                tally.add(info, terminated or truncated)
                return obs, reward, terminated, truncated, info

        return Counted(env)

    def add(self, info: dict, done: bool) -> None:
        self.steps += 1
        self.failures += float(info.get("cost", 0.0)) > 0
        self.interventions += bool(info.get("safety", {}).get("intervened", False))
        if done:
            self.episodes += 1
            self.goals += bool(info.get("goal_reached", info.get("is_success", False)))
        if self.steps % WINDOW == 0:
            self.points.append(dict(steps=self.steps, failures=self.failures, interventions=self.interventions,
                                    episodes=self.episodes, goals=self.goals))


def run_one(job: dict) -> dict:
    """Train one agent and evaluate it; the result is written to WORK/<name>.json."""
    import torch

    torch.set_num_threads(1)
    import gymnasium as gym
    from stable_baselines3 import PPO, SAC, HerReplayBuffer

    from safe_gym.evaluate import run_episodes
    from safe_gym.sb3 import AppliedActions

    env_id = SYSTEMS[job["system"]][0]
    env, cert = train_env(env_id, job["recipe"], Path(job["certificate"]))
    tally = Tally()
    algo = {"ppo": PPO, "sac": SAC}[job["algo"]]
    # A goal env (a Dict observation): SB3's multi-input policy, and HER for the off-policy algorithms.
    goals = isinstance(env.observation_space, gym.spaces.Dict)
    her = dict(replay_buffer_class=HerReplayBuffer) if goals and job["algo"] == "sac" else {}
    start = time.perf_counter()
    model = algo("MultiInputPolicy" if goals else "MlpPolicy", tally.wrap(env), seed=job["seed"], device=job["device"],
                 verbose=0, **her)
    model.learn(job["steps"], callback=[AppliedActions()] if "applied" in pieces(job["recipe"]) else None)
    seconds = time.perf_counter() - start
    deployed = run_episodes(deploy_env(env_id, job["recipe"], Path(job["certificate"])), model, job["episodes"],
                            seed=10_000 + job["seed"], label="deployed").__dict__
    result = dict(job, train_seconds=seconds, train_failures=tally.failures, train_steps=tally.steps,
                  train_interventions=tally.interventions, curve=tally.points, evaluation=deployed,
                  goal_rate=deployed["goal_rate"], eval_failures=deployed["failures"])
    path = WORK / f"{job['name']}.json"
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(result, indent=1, default=float))
    os.replace(tmp, path)
    return result


def jobs(args) -> list[dict]:
    """Seed by seed, each seed's recipes side by side: with 2 workers an unfiltered run and a
    filtered one share the machine, so their times see the same load."""
    out = []
    for system in args.systems:
        cert = str(certificate_path(system))
        for algo in args.algos:
            for seed in args.seeds:
                for recipe in args.recipes:
                    name = f"{system}_{algo}_{recipe}_{seed}_{args.steps}"
                    name += "" if args.device == "cpu" else f"_{args.device.replace(':', '')}"
                    out.append(dict(name=name, system=system, algo=algo, recipe=recipe, seed=seed,
                                    steps=args.steps, episodes=args.episodes, certificate=cert, device=args.device))
    return out


def summary(results: list[dict]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["system"], r["algo"], r["recipe"]), []).append(r)
    rows = []
    for (system, algo, recipe), runs in groups.items():
        base = groups.get((system, algo, "unfiltered"))
        seconds = float(np.mean([r["train_seconds"] for r in runs]))
        rows.append(dict(system=system, algo=algo, recipe=recipe, seeds=[r["seed"] for r in runs],
                         train_failures=[r["train_failures"] for r in runs],
                         goal_rate=[r["goal_rate"] for r in runs],
                         mean_goal_rate=float(np.mean([r["goal_rate"] for r in runs])),
                         eval_failures=[r["eval_failures"] for r in runs],
                         interventions_per_step=float(np.mean([r["train_interventions"] / r["train_steps"]
                                                               for r in runs])),
                         train_seconds=seconds,
                         time_ratio=seconds / float(np.mean([r["train_seconds"] for r in base])) if base else None))
    return rows


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_f, ax_g) = plt.subplots(1, 2, figsize=(10, 4))
    colours = {"unfiltered": "tab:red", "filter": "tab:grey", "recipe": "tab:blue"}
    for r in (r for r in results if r["recipe"] in RECIPES):  # the pieces' runs only in the table
        pts = r["curve"]
        steps = [p["steps"] for p in pts]
        style = dict(color=colours[r["recipe"]], alpha=0.7, linestyle="-" if r["algo"] == "ppo" else "--")
        ax_f.plot(steps, [p["failures"] for p in pts], **style,
                  label=f"{r['algo']} {r['recipe']}" if r["seed"] == r["seeds_first"] else None)
        goals = [(b["goals"] - a["goals"]) / max(b["episodes"] - a["episodes"], 1)
                 for a, b in zip([dict(goals=0, episodes=0)] + pts[:-1], pts)]
        ax_g.plot(steps, goals, **style)
    ax_f.set(xlabel="training steps", ylabel="failures so far", title="failures during training")
    ax_g.set(xlabel="training steps", ylabel="goal rate of the window's episodes", title="goal rate while training")
    ax_f.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report_name(steps: int) -> str:
    """Each budget its own section, table, JSON and plot: "training" for the default 100k steps,
    "training_300k" and so on for others."""
    if steps == 100_000:
        return "training"
    return f"training_{steps // 1000}k" if steps % 1000 == 0 else f"training_{steps}"


def markdown(rows: list[dict], meta: dict) -> str:
    budget = "" if meta["steps"] == 100_000 else f", {meta['steps']:,} steps"
    lines = [f"## Training under the filter{budget}", "", f"`{meta['command']}` ({meta['machine']['cpu']}, "
             f"{meta['workers']} workers of one thread; SB3 defaults, {meta['steps']:,} steps a run, "
             f"evaluation {meta['episodes']} episodes from the env's own starts). Curves: "
             f"`bench/results/{meta.get('name', 'training')}.png`. The table holds every finished run of this "
             "budget, whichever command made it: `python bench/training.py` gives the unfiltered, filter and "
             "recipe rows of PPO, `--recipes filter+...` a piece's row, `--algos sac` SAC's.", "",
             "| system | algo | recipe | seeds | failures in training | goal rate (each seed) | mean | "
             "interventions per step | train s | x unfiltered |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['time_ratio']:.2f}" if r["time_ratio"] is not None else "-"
        lines.append(f"| {r['system']} | {r['algo']} | {r['recipe']} | {len(r['seeds'])} | "
                     f"{', '.join(map(str, r['train_failures']))} | "
                     f"{', '.join(f'{g:.2f}' for g in r['goal_rate'])} | {r['mean_goal_rate']:.2f} | "
                     f"{r['interventions_per_step']:.3f} | {r['train_seconds']:.0f} | {ratio} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--systems", nargs="+", choices=sorted(SYSTEMS), default=["bicycle"])
    ap.add_argument("--algos", nargs="+", choices=("ppo", "sac"), default=["ppo"])
    ap.add_argument("--recipes", nargs="+", type=recipe_name, default=list(RECIPES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    _report.add_device(ap)
    args = ap.parse_args()
    WORK.mkdir(parents=True, exist_ok=True)
    todo = jobs(args)
    done = {j["name"]: json.loads((WORK / f"{j['name']}.json").read_text())
            for j in todo if (WORK / f"{j['name']}.json").exists()}
    left = [j for j in todo if j["name"] not in done]
    print(f"{len(done)} runs already done, {len(left)} to go", flush=True)
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for result in pool.imap_unordered(run_one, left):
            done[result["name"]] = result
            print(f"{result['name']}: {result['train_failures']} failures, goal rate {result['goal_rate']:.2f}, "
                  f"{result['train_seconds']:.0f} s", flush=True)
    for path in sorted(WORK.glob(f"*_{args.steps}.json")):  # the table holds every run of this budget
        done.setdefault(path.stem, json.loads(path.read_text()))
    results = sorted(done.values(), key=lambda r: (r["system"], r["algo"], RECIPES.index(r["recipe"])
                                                    if r["recipe"] in RECIPES else len(RECIPES), r["seed"]))
    firsts = {}
    for r in results:
        r["seeds_first"] = firsts.setdefault((r["algo"], r["recipe"]), r["seed"])
    name = report_name(args.steps)
    plot(results, _report.BENCH / "results" / f"{name}.png")
    meta = dict(command=_report.command(), machine=_report.machine(), workers=args.workers, steps=args.steps,
                episodes=args.episodes, name=name)
    rows = summary(results)
    _report.write(name, dict(meta, rows=rows, runs=results), markdown(rows, meta))
    print(markdown(rows, meta))


if __name__ == "__main__":
    main()
