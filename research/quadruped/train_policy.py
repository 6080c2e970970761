"""Train the quadruped's low-level policy with Stable-Baselines3 PPO, and ship it.

    python -m research.quadruped.train_policy --steps 3000000 --work-dir runs/quadruped_policy
    python -m research.quadruped.train_policy --work-dir runs/quadruped_policy \
        --export envs/quadruped/data/policy.safetensors

Seeded; checkpointed atomically every ``--checkpoint-every`` rollouts into the
work directory (the policy and value networks, Adam's state, the observation and
return normalisers, the step count: safetensors + JSON, no pickle). A rerun with
the same work directory resumes from the last checkpoint (the environments are
reseeded from the seed and the step count, so a resumed run is seeded but not
bit-identical to an uninterrupted one); the checkpoint records the env's options
(``--yaw-weight``, ``--commands``, ``--mirror``, ``--command-period``) and a resume with others is refused.
``--init CHECKPOINT`` starts a new run from another run's networks and normalisers.
``--export`` writes the actor as a ``LowLevelPolicy`` file with its measured
tracking error (and, with ``--mirror``, the flag that makes it act mirrored on r^c < 0).
``--frame travel`` trains the travel-frame policy of ``envs.quadruped.locomotion``,
with ``--quarter-turns`` through the legs' quarter-turn relabelling; ``--init-walker
FILE`` starts its actor from an exported torso-frame walker (``walker_start``),
``--critic-warmup N`` first fits the new critic for N steps with the actor frozen,
and ``--learning-rate`` / ``--fixed-normaliser`` make the fine-tuning gentler.
``--init-policy FILE`` fine-tunes an exported policy of the run's own kind, and
``--drawn-starts P`` starts a share P of the episodes from the verification's draw
(``envs.quadruped.lift``). The shipped travel policy, in two stages (the first from
the walker, the second from the first's export, on drawn starts too):

    python -m research.quadruped.train_policy --frame travel --quarter-turns \
        --init-walker envs/quadruped/data/policy.safetensors --critic-warmup 150000 \
        --learning-rate 5e-5 --steps 8212480 --work-dir runs/travel_policy
    python -m research.quadruped.train_policy --frame travel --quarter-turns \
        --init-walker envs/quadruped/data/policy.safetensors --critic-warmup 150000 \
        --learning-rate 5e-5 --work-dir runs/travel_policy --export runs/travel_stage1.safetensors
    python -m research.quadruped.train_policy --frame travel --quarter-turns \
        --init-policy runs/travel_stage1.safetensors --critic-warmup 100000 --learning-rate 5e-5 \
        --drawn-starts 0.3 --steps 2334720 --work-dir runs/travel_drawn
    python -m research.quadruped.train_policy --frame travel --quarter-turns \
        --init-policy runs/travel_stage1.safetensors --critic-warmup 100000 --learning-rate 5e-5 \
        --drawn-starts 0.3 --work-dir runs/travel_drawn --export envs/quadruped/data/travel_policy.safetensors
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from envs._files import replace_atomically
from envs.quadruped import mirror
from envs.quadruped.body import ACTION_DIM, PROPRIO_DIM
from envs.quadruped.locomotion import COMMAND_HIGH, COMMAND_LOW, COMMAND_MIXES, FRAMES, YAW_WEIGHT, LocomotionEnv
from envs.quadruped.policy import LowLevelPolicy, tracking_error

CHECKPOINT = "checkpoint.safetensors"
SETTINGS = dict(n_steps=256, batch_size=256, n_epochs=10, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95,
                clip_range=0.2, ent_coef=0.0, max_grad_norm=0.5)
NET = dict(net_arch=dict(pi=[128, 128], vf=[128, 128]), log_std_init=-0.5)


# LocomotionEnv's own defaults: options left at them are not recorded in a checkpoint
ENV_DEFAULTS = {k: p.default for k, p in inspect.signature(LocomotionEnv).parameters.items()}


def make_model(n_envs: int, seed: int, vec: str, env_kwargs: dict | None = None, settings: dict | None = None):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor, VecNormalize

    kind = SubprocVecEnv if vec == "subproc" else DummyVecEnv
    make = functools.partial(LocomotionEnv, **(env_kwargs or {}))
    venv = VecNormalize(VecMonitor(kind([make for _ in range(n_envs)])), clip_obs=10.0, gamma=SETTINGS["gamma"])
    venv.seed(seed)
    return PPO("MlpPolicy", venv, policy_kwargs=NET, seed=seed, verbose=0, device="cpu", **(settings or SETTINGS))


def save_checkpoint(path: Path, model, meta: dict) -> None:
    """Networks, Adam's state and the normalisers in one safetensors file, atomically."""
    tensors = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    opt = model.policy.optimizer.state_dict()
    for pid, state in opt["state"].items():
        for k, v in state.items():
            tensors[f"opt.{pid}.{k}"] = torch.as_tensor(v).detach().clone()
    norm = model.get_env()
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(norm, name)
        tensors[f"{name}.mean"] = torch.as_tensor(np.asarray(rms.mean, np.float64))
        tensors[f"{name}.var"] = torch.as_tensor(np.asarray(rms.var, np.float64))
        tensors[f"{name}.count"] = torch.tensor([float(rms.count)], dtype=torch.float64)
    header = {"meta": json.dumps({**meta, "num_timesteps": int(model.num_timesteps)}),
              "param_groups": json.dumps(opt["param_groups"])}
    replace_atomically(path, lambda tmp: save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp),
                                                   metadata=header))


def load_checkpoint(path: Path, model, meta: dict, weights_only: bool = False) -> None:
    """Resume from ``path`` (its settings must be ``meta``'s), or with ``weights_only``
    start from its networks and normalisers (a warm start: new optimiser, step 0)."""
    header = _checkpoint_header(path)
    saved = json.loads(header["meta"])
    mismatch = {k: (saved.get(k), v) for k, v in meta.items() if saved.get(k) != v}
    if mismatch and not weights_only:
        raise ValueError(f"{path} was made with other settings {mismatch}: use another --work-dir")
    t = load_file(str(path))
    try:
        model.policy.load_state_dict({k[7:]: v for k, v in t.items() if k.startswith("policy.")})
    except RuntimeError as e:
        raise ValueError(f"{path} holds networks of another shape than this run's: {e}") from None
    _load_normalisers(model, t)
    if weights_only:
        return
    groups = json.loads(header["param_groups"])
    state: dict = {}
    for k, v in t.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    model.policy.optimizer.load_state_dict({"state": state, "param_groups": groups})
    model.num_timesteps = int(saved["num_timesteps"])


def _load_normalisers(model, t: dict) -> None:
    norm = model.get_env()
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(norm, name)
        rms.mean = t[f"{name}.mean"].numpy().astype(np.float64).reshape(np.shape(rms.mean))
        rms.var = t[f"{name}.var"].numpy().astype(np.float64).reshape(np.shape(rms.var))
        rms.count = float(t[f"{name}.count"][0])


def mirror_model(model) -> None:
    """Turn a PPO model into its mirror image in place: the new actor does in the mirrored
    world what the old one did in the real one, a(obs) -> M_a a(M_o obs) (the critic alike).
    A policy that learned to turn one way (without ``--mirror``) so seeds a ``--mirror`` run,
    whose network must turn left. M_o, M_a are signed permutations and their own inverses."""
    m_obs = torch.as_tensor(mirror.observation(np.eye(PROPRIO_DIM + 2)), dtype=torch.float64)
    m_act = torch.as_tensor(mirror.action(np.eye(ACTION_DIM)), dtype=torch.float64)
    policy = model.policy
    with torch.no_grad():
        for net in (policy.mlp_extractor.policy_net, policy.mlp_extractor.value_net):
            first = net[0].weight
            first.copy_((first.double() @ m_obs).to(first.dtype))
        for p in (policy.action_net.weight, policy.action_net.bias, policy.log_std):
            signed = m_act.abs() if p is policy.log_std else m_act
            p.copy_((signed @ p.double()).to(p.dtype))
    rms = model.get_env().obs_rms
    rms.mean = (m_obs.numpy() @ rms.mean).astype(np.float64)
    rms.var = (np.abs(m_obs.numpy()) @ rms.var).astype(np.float64)


def walker_start(model, walker: LowLevelPolicy, log_std: float = -1.0) -> None:
    """Set a travel-frame model's actor to a torso-frame walker (an exported LowLevelPolicy):
    its command columns (v^c, r^c) read v cos a and r, so at a = 0 the new actor is the
    walker, and the other travel features start with weight 0. Their normaliser entries
    get the spread of a within 45 degrees (quarter turns); the critic is left untrained."""
    n_walker, n_model = PROPRIO_DIM + 2, model.observation_space.shape[0]
    if walker.meta.get("frame", "torso") != "torso" or walker.meta.get("mirror") or walker.obs_dim != n_walker:
        raise ValueError(f"--init-walker takes a torso-frame, unmirrored policy of {n_walker} inputs")
    if n_model != PROPRIO_DIM + 5:
        raise ValueError("--init-walker starts a travel-frame run (--frame travel)")
    policy = model.policy
    layers = [m for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)] + [policy.action_net]
    if [tuple(m.weight.shape) for m in layers[1:]] != [w.shape for w in walker.weights[1:]] or \
            layers[0].weight.shape[0] != walker.weights[0].shape[0]:
        raise ValueError("--init-walker needs a walker of this run's widths")
    columns = list(range(PROPRIO_DIM)) + [PROPRIO_DIM, PROPRIO_DIM + 4]  # proprio, v^c -> v cos a, r^c -> r
    first = np.zeros((walker.weights[0].shape[0], n_model))
    first[:, columns] = walker.weights[0]
    mean, var = np.zeros(n_model), np.ones(n_model)
    mean[columns], var[columns] = walker.mean, walker.var
    mean[PROPRIO_DIM + 2], var[PROPRIO_DIM + 2] = 0.9, 0.01  # cos a, |a| <= 45 degrees
    var[PROPRIO_DIM + 1], var[PROPRIO_DIM + 3] = 0.1 * walker.var[PROPRIO_DIM], 0.17  # v sin a, sin a
    with torch.no_grad():
        for m, w, b in zip(layers, [first] + walker.weights[1:], walker.biases):
            m.weight.copy_(torch.as_tensor(w, dtype=m.weight.dtype))
            m.bias.copy_(torch.as_tensor(b, dtype=m.bias.dtype))
        policy.log_std.fill_(log_std)
    rms = model.get_env().obs_rms
    rms.mean, rms.var, rms.count = mean, var, 1e5  # a large count: the walker's statistics move slowly


def policy_start(model, policy: LowLevelPolicy, env_kwargs: dict, log_std: float = -1.0) -> None:
    """Set a model's actor and observation normaliser to an exported LowLevelPolicy of the
    same frame, relabelling and widths (a fine-tuning of a shipped policy whose checkpoint is
    gone); the critic is left untrained (``--critic-warmup``)."""
    frame, quarters = env_kwargs.get("frame", "torso"), bool(env_kwargs.get("quarter_turns", False))
    if policy.meta.get("frame", "torso") != frame or bool(policy.meta.get("quarter_turns")) != quarters or \
            policy.meta.get("mirror"):
        raise ValueError(f"--init-policy takes an unmirrored {frame}-frame policy with quarter_turns={quarters}, "
                         f"as this run trains; got frame={policy.meta.get('frame', 'torso')}, "
                         f"quarter_turns={policy.meta.get('quarter_turns', False)}, mirror={policy.meta.get('mirror')}")
    layers = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    layers.append(model.policy.action_net)
    if [tuple(m.weight.shape) for m in layers] != [w.shape for w in policy.weights]:
        raise ValueError("--init-policy needs a policy of this run's inputs and widths")
    with torch.no_grad():
        for m, w, b in zip(layers, policy.weights, policy.biases):
            m.weight.copy_(torch.as_tensor(w, dtype=m.weight.dtype))
            m.bias.copy_(torch.as_tensor(b, dtype=m.bias.dtype))
        model.policy.log_std.fill_(log_std)
    rms = model.get_env().obs_rms
    rms.mean, rms.var, rms.count = policy.mean.copy(), policy.var.copy(), 1e5  # as walker_start


def freeze_actor(model, frozen: bool) -> None:
    """Train only the critic (PPO's policy loss then moves nothing): a warm-started actor
    keeps walking while its new critic learns what that walking is worth."""
    policy = model.policy
    for p in [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters(), policy.log_std]:
        p.requires_grad_(not frozen)


def _checkpoint_header(path) -> dict:
    """A train_policy checkpoint's header; a clear error for anything else."""
    from safetensors import SafetensorError, safe_open

    if not Path(path).is_file():
        raise FileNotFoundError(f"no train_policy checkpoint at {path}")
    try:
        with safe_open(str(path), "pt") as f:
            header, keys = f.metadata() or {}, list(f.keys())
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{path} is not a train_policy checkpoint ({e})") from None
    if "meta" not in header or "param_groups" not in header or not any(k.startswith("policy.") for k in keys):
        raise ValueError(f"{path} is not a train_policy checkpoint (an exported LowLevelPolicy is not one either)")
    return header


def _header_of(path: Path) -> dict:
    """What a checkpoint says of how it was made (its settings, ``distill``'s report)."""
    return json.loads(_checkpoint_header(path)["meta"])


def actor(model) -> LowLevelPolicy:
    """The deterministic actor of an SB3 PPO model as a LowLevelPolicy."""
    layers = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    layers.append(model.policy.action_net)
    norm = model.get_env()
    return LowLevelPolicy(norm.obs_rms.mean, norm.obs_rms.var, [m.weight.detach().double().numpy() for m in layers],
                          [m.bias.detach().double().numpy() for m in layers], clip_obs=norm.clip_obs,
                          epsilon=norm.epsilon)


def command_grid(low=COMMAND_LOW, high=COMMAND_HIGH, n: int = 4) -> np.ndarray:
    v, r = np.meshgrid(np.linspace(low[0], high[0], n), np.linspace(low[1], high[1], n), indexing="ij")
    return np.stack([v.ravel(), r.ravel()], 1)


def train(steps: int, work_dir: Path, seed: int = 0, n_envs: int = 8, vec: str = "dummy",
          checkpoint_every: int = 10, progress: bool = True, env_kwargs: dict | None = None,
          init: Path | None = None, init_mirrored: bool = False, init_walker: Path | None = None,
          init_policy: Path | None = None,
          critic_warmup: int = 0, learning_rate: float = SETTINGS["learning_rate"], init_log_std: float = -1.0,
          fixed_normaliser: bool = False):
    """PPO for ``steps`` env steps in all; ``env_kwargs`` go to ``LocomotionEnv``;
    ``init``: a checkpoint to warm-start a new run from (ignored when resuming), with
    ``init_mirrored`` its mirror image (``mirror_model``); ``init_walker``: an exported
    torso-frame policy to start a travel-frame run's actor from (``walker_start``), and
    ``init_policy``: an exported policy of the run's own kind to fine-tune (``policy_start``);
    ``critic_warmup`` env steps with the actor frozen (``freeze_actor``) first, its
    exploration noise ``init_log_std``; ``learning_rate`` replaces PPO's 3e-4 (a warm
    start may want less); ``fixed_normaliser`` keeps the observation normaliser where it
    starts (a warm-started actor's inputs then mean what they meant to the walker)."""
    if not (math.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"learning_rate must be a positive number, got {learning_rate}")
    if sum(bool(x) for x in (init, init_walker, init_policy)) > 1:
        raise ValueError("--init, --init-walker and --init-policy each say where to start: give one")
    if critic_warmup < 0:
        raise ValueError(f"critic_warmup is a number of env steps >= 0, got {critic_warmup}")
    from stable_baselines3.common.callbacks import BaseCallback

    work_dir.mkdir(parents=True, exist_ok=True)
    env_kwargs = dict(env_kwargs or {})
    settings = {**SETTINGS, "learning_rate": float(learning_rate)}
    meta = {"seed": seed, "n_envs": n_envs, "settings": settings, "net": json.dumps(NET)}
    # options at their defaults stay out of the record, so checkpoints from before they existed resume
    env_kwargs = {k: v for k, v in env_kwargs.items() if ENV_DEFAULTS.get(k, object()) != v}
    if env_kwargs:
        meta["env"] = json.dumps(env_kwargs, sort_keys=True)
    if init:
        meta["init"] = str(init)
    if init_mirrored:
        meta["init_mirrored"] = True
    if init_walker or init_policy:
        meta["init_walker" if init_walker else "init_policy"] = str(init_walker or init_policy)
        if init_log_std != -1.0:
            meta["init_log_std"] = float(init_log_std)
    if critic_warmup:
        meta["critic_warmup"] = int(critic_warmup)
    if fixed_normaliser:
        meta["fixed_normaliser"] = True
    model = make_model(n_envs, seed, vec, env_kwargs, settings)
    ckpt = work_dir / CHECKPOINT
    if ckpt.exists():
        load_checkpoint(ckpt, model, meta)
        model.get_env().seed(seed + model.num_timesteps)
    elif init:
        load_checkpoint(Path(init), model, meta, weights_only=True)
        if init_mirrored and env_kwargs.get("frame") == "travel":
            raise ValueError("--init-mirrored mirrors a torso-frame policy; a travel-frame run has no mirror")
        if init_mirrored:
            mirror_model(model)
    elif init_walker:
        walker_start(model, LowLevelPolicy.load(init_walker), init_log_std)
    elif init_policy:
        policy_start(model, LowLevelPolicy.load(init_policy), env_kwargs, init_log_std)
    freeze_actor(model, model.num_timesteps < critic_warmup)
    if fixed_normaliser:
        model.get_env().obs_rms.update = lambda batch: None  # VecNormalize's running statistics stay put
    started, done = time.perf_counter(), model.num_timesteps
    bar = tqdm(total=steps, initial=done, disable=not progress, unit="step", desc="PPO")

    class Checkpoints(BaseCallback):
        rollouts = 0

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            bar.update(self.model.num_timesteps - bar.n)
            episodes = self.model.ep_info_buffer
            if episodes:
                bar.set_postfix(ep_return=f"{np.mean([e['r'] for e in episodes]):.1f}",
                                ep_length=f"{np.mean([e['l'] for e in episodes]):.0f}")
            if self.model.num_timesteps >= critic_warmup:
                freeze_actor(self.model, False)
            Checkpoints.rollouts += 1
            if Checkpoints.rollouts % checkpoint_every == 0:
                save_checkpoint(ckpt, self.model, meta)

    if steps > done:
        model.learn(steps - done, callback=Checkpoints(), reset_num_timesteps=False)
        save_checkpoint(ckpt, model, meta)
    bar.close()
    seconds = time.perf_counter() - started
    return model, {"steps": int(model.num_timesteps), "seconds_this_run": seconds,
                   "steps_per_second_this_run": (model.num_timesteps - done) / max(seconds, 1e-9)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3_000_000, help="environment steps in all (default 3M)")
    ap.add_argument("--work-dir", default="runs/quadruped_policy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--vec", choices=("dummy", "subproc"), default="dummy")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these small nets)")
    ap.add_argument("--checkpoint-every", type=int, default=10, help="rollouts between checkpoints")
    ap.add_argument("--yaw-weight", type=float, default=YAW_WEIGHT, help="weight of |r - r^c| in the reward")
    ap.add_argument("--commands", choices=COMMAND_MIXES, default="uniform",
                    help="training command mix (locomotion.draw_command)")
    ap.add_argument("--mirror", action="store_true",
                    help="train through the left-right mirror: the network sees r^c >= 0 only")
    ap.add_argument("--command-period", type=float, default=3.0, help="seconds between new training commands")
    ap.add_argument("--frame", choices=FRAMES, default="torso",
                    help="travel: the yaw rate turns a heading the policy walks along, torso free (locomotion.py)")
    ap.add_argument("--travel-spread", type=float, default=math.pi,
                    help="travel frame: the reset's heading is within this of the torso's yaw (rad)")
    ap.add_argument("--across-weight", type=float, default=1.0,
                    help="travel frame: the weight of the speed across the heading in the reward")
    ap.add_argument("--quarter-turns", action="store_true",
                    help="travel frame: relabel the legs so the network walks within 45 degrees of its torso axis")
    ap.add_argument("--init", help="warm-start a new run from this checkpoint's networks and normalisers")
    ap.add_argument("--init-mirrored", action="store_true", help="warm-start from the mirror image of --init")
    ap.add_argument("--init-walker", help="travel frame: start the actor from this exported torso-frame policy")
    ap.add_argument("--init-policy", help="fine-tune this exported policy (the run's frame and widths)")
    ap.add_argument("--drawn-starts", type=float, default=0.0,
                    help="share of episodes that start from a verification draw (locomotion.py)")
    ap.add_argument("--critic-warmup", type=int, default=0, help="env steps that train the critic only, first")
    ap.add_argument("--init-log-std", type=float, default=-1.0,
                    help="--init-walker, --init-policy: the actor's log std to start at")
    ap.add_argument("--fixed-normaliser", action="store_true", help="keep the observation normaliser fixed")
    ap.add_argument("--learning-rate", type=float, default=SETTINGS["learning_rate"], help="PPO's (default 3e-4)")
    ap.add_argument("--export", help="write the actor as a LowLevelPolicy file here, with its tracking error")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    work_dir = Path(args.work_dir)
    env_kwargs = dict(yaw_weight=args.yaw_weight, commands=args.commands, mirror=args.mirror,
                      command_period=args.command_period, frame=args.frame, travel_spread=args.travel_spread,
                      across_weight=args.across_weight, quarter_turns=args.quarter_turns)
    if args.drawn_starts:
        from envs.quadruped.env import STATE_HIGH, STATE_LOW

        env_kwargs.update(drawn_starts=args.drawn_starts, drawn_box=[list(STATE_LOW), list(STATE_HIGH)])
    model, info = train(args.steps, work_dir, args.seed, args.envs, args.vec, args.checkpoint_every,
                        env_kwargs=env_kwargs, init=args.init, init_mirrored=args.init_mirrored,
                        init_walker=args.init_walker, init_policy=args.init_policy,
                        critic_warmup=args.critic_warmup,
                        learning_rate=args.learning_rate, init_log_std=args.init_log_std,
                        fixed_normaliser=args.fixed_normaliser)
    print(json.dumps(info))
    if args.export:
        policy = actor(model)
        policy.meta.update(mirror=args.mirror, frame=args.frame, quarter_turns=args.quarter_turns)
        report = tracking_error(policy, command_grid())
        keys = ("v_error", "lateral_error" if args.frame == "travel" else "yaw_rate_error", "falls", "v_error_by_speed")
        policy.meta.update(trained=info, command_low=list(COMMAND_LOW), command_high=list(COMMAND_HIGH),
                           frame_skip=5, env=env_kwargs, tracking={k: report[k] for k in keys})
        if args.init:
            policy.meta["init"] = {"checkpoint": args.init, **_header_of(Path(args.init))}
        for name in ("init_walker", "init_policy"):
            if getattr(args, name):
                policy.meta[name] = getattr(args, name)
        policy.save(args.export)
        (work_dir / "tracking.json").write_text(json.dumps(report, indent=1))
        print(json.dumps({k: report[k] for k in keys}))


if __name__ == "__main__":
    main()
