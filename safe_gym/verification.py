"""Verify a certificate: closed-loop rollouts of its safe policy through the env's
black box, and the conformal delta (``reach.verify``) that becomes the filter's
default threshold."""

from __future__ import annotations

import copy
import math
import pickle
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from reach.parallel import Processes, Ray, as_executor, run_shards
from reach.verify import RULES, max_violations, rollout_costs, select_delta, zero_violation_samples
from safe_gym.certificate import Certificate
from safe_gym.guard import candidate_controls, check_guard, guarded_action
from safe_gym.rollout_log import RolloutLog, check_checkpoint, fingerprint, seconds_in
from safe_gym.validate import env_instance, integer, number

__all__ = ["FALLS", "CopyRollouts", "VerifySettings", "env_rollouts", "rollout_samples", "verify"]

FELL = -1e9  # the cost of a rollout that failed outside l (a fall): a violation whatever delta
HOLDS = ("control_period", "step", "paper")  # see VerifySettings
PAPER_PERIOD = 0.0025  # s: the paper's verification re-evaluates the safe action this often (METHOD.md 6.2)
FALLS = ("violation", "margin")  # a fall is unsafe whatever V, or judged by l alone (the paper's failure set)


def _check_falls(falls) -> None:
    """One rule of FALLS, or a tuple of them (costs by each rule from the same rollouts)."""
    rules = (falls,) if isinstance(falls, str) else tuple(falls) if isinstance(falls, (tuple, list)) else ()
    if not rules or any(r not in FALLS for r in rules):
        raise ValueError(f"falls must be one of {FALLS} or a tuple of them, got {falls!r}")


def _by_rule(cost: np.ndarray, fell: np.ndarray, falls):
    """J under the fall rule ``falls`` [N], or {rule: J} for a tuple of rules."""
    def one(rule):
        return torch.from_numpy(np.where(fell, FELL, cost) if rule == "violation" else cost)
    return one(falls) if isinstance(falls, str) else {rule: one(rule) for rule in falls}


def rollout_samples(cert: Certificate, env: gym.Env, settings: VerifySettings | None = None, *, falls=None,
                    checkpoint=None, backend="local", progress: bool = True) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(V, J, hold_steps) at ``settings.n_samples`` uniform states of the certificate's box
    (``settings.seed``): V the certificate's value, J the smallest l along the safe policy's
    rollout (held and guarded as ``settings`` says); float64 [N] each. Both rules of
    ``select_delta`` read the same samples. ``falls``: in place of ``settings.falls``, a tuple of
    fall rules (``FALLS``): J is then {rule: J} from one set of rollouts (the rules differ only
    for envs that report falls). ``checkpoint``, ``backend``: see ``verify``."""
    settings = settings or VerifySettings()
    if not isinstance(settings, VerifySettings):
        raise TypeError(f"settings must be a safe_gym.VerifySettings, got {type(settings).__name__}")
    n_samples, seed, hold, guard = settings.n_samples, settings.seed, settings.hold, settings.guard
    falls = settings.falls if falls is None else falls
    executor = as_executor(backend)
    if hold not in HOLDS:
        raise ValueError(f"hold must be one of {HOLDS}, got {hold!r}")
    _check_falls(falls)
    if not cert.is_bound_to(env):
        cert.bind(env)
    check_guard(guard, env, ())  # the number first; the candidates only where a guard runs
    candidates = candidate_controls(cert, None, env.action_space) if guard else None
    guard = check_guard(guard, env, candidates)
    if guard and not getattr(env.unwrapped, "partial_state", False):
        raise ValueError("guard= is for envs rolled out through env copies (partial_state)")
    problem, box = cert.problem, cert.binding.box
    hold_steps = 1
    if hold == "control_period":
        period = getattr(env.unwrapped, "dt", None)
        hold_steps = max(1, round(period / box.dt)) if period else 1
    elif hold == "paper":
        hold_steps = max(1, round(PAPER_PERIOD / box.dt))
    gen = torch.Generator().manual_seed(seed)
    states = problem.state_box.sample(n_samples, generator=gen, dtype=torch.float64)
    if hold == "paper" and not getattr(env.unwrapped, "partial_state", False):
        try:  # fail before the rollouts, not in their middle
            cert.value_function.value(states[:1], problem.horizon / 2)
        except ValueError as e:
            raise ValueError(f"hold='paper' needs the value at every time of the horizon: {e}") from None
    if getattr(env.unwrapped, "partial_state", False):
        if hold == "paper":
            raise ValueError("hold='paper' needs a closed-form black box; this env rolls out through env copies "
                             "at its control period")
        steps = max(1, round(problem.horizon / env.unwrapped.dt))
        with tqdm(total=n_samples, disable=not progress, desc="verification rollouts", unit="state") as bar:
            rollouts = CopyRollouts(steps, seed=seed, falls=falls, guard=guard, candidates=candidates)
            starts, costs = env_rollouts(env, cert.policy, states, rollouts, progress=bar.update,
                                         workers=executor.workers if isinstance(executor, Processes) else executor or 2,
                                         checkpoint=checkpoint,
                                         key=cert.policy_digest() if checkpoint is not None else None)
        values = torch.cat([cert.value(starts[i:i + 65536]) for i in range(0, n_samples, 65536)]).double()
        return values, costs, 1
    values = torch.cat([cert.value(states[i:i + 65536]) for i in range(0, n_samples, 65536)]).double()
    with tqdm(total=n_samples, disable=not progress, desc="verification rollouts", unit="state") as bar:
        costs = _closed_form_costs(cert, env, states, hold_steps, hold == "paper", seed, checkpoint, bar.update,
                                   executor)
    return values, costs if isinstance(falls, str) else {rule: costs for rule in falls}, hold_steps


CHUNK = 65536  # states per checkpointed part of closed-form rollouts (4 of rollout_costs' batches)
SHARD = 16384  # states per rollout batch: the unit that runs in process or as one Ray task


def _closed_form_costs(cert, env, states, hold_steps, time_varying, seed, checkpoint, progress,
                       executor=None) -> torch.Tensor:
    """rollout_costs through the certificate's black box, shard by shard (in process or on
    ``executor``), kept chunk by chunk in ``checkpoint``. The shards are SHARD states
    whatever runs them, so the costs are the same bit for bit."""
    shared = (cert.binding.box, cert.problem, cert.policy, hold_steps, time_varying)
    here = None if executor is not None else progress  # in process: progress within each shard

    def run(x) -> np.ndarray:  # x's rollouts, its shards gathered in order
        shards = [(x[a:a + SHARD],) for a in range(0, len(x), SHARD)]
        out = {}
        for i, cost in run_shards(executor, _rollout_shard, shards, (*shared, here) if here else shared):
            out[i] = cost
            if executor is not None:
                progress(len(cost))
        return np.concatenate([out[i] for i in range(len(shards))])
    if checkpoint is None:
        return torch.from_numpy(run(states))
    spec = env.spec
    settings = {"kind": "closed-form", "key": cert.policy_digest(), "env": None if spec is None else
                [spec.id, spec.kwargs], "seed": seed, "hold_steps": hold_steps, "time_varying": time_varying,
                "chunk": CHUNK}
    chunks = list(range(0, len(states), CHUNK))
    log = RolloutLog(checkpoint, fingerprint(settings, states.numpy()), len(chunks))
    try:
        progress(sum(len(p["cost"]) for p in log.parts.values()))
        for k, a in enumerate(chunks):
            if k not in log.parts:
                log.add(k, cost=run(states[a:a + CHUNK]))
    finally:
        log.flush()
    return torch.from_numpy(np.concatenate([log.parts[k]["cost"] for k in range(len(chunks))]))


def _rollout_shard(box, problem, policy, hold_steps, time_varying, *rest) -> np.ndarray:
    """One shard's costs, float64 numpy; ``rest``: (progress, x) in process, (x,) on Ray."""
    progress, x = (rest[0], rest[1]) if len(rest) == 2 else (None, rest[0])
    return rollout_costs(box, problem, policy, x, hold_steps=hold_steps, batch_size=SHARD,
                         time_varying=time_varying, progress=progress).double().numpy()


@dataclass(frozen=True)
class CopyRollouts:
    """How ``env_rollouts`` rolls out: ``steps`` env steps from each start under u = policy(x)
    (one control per step, the filter's period); J is the min of ``margin`` along each rollout
    (l on [B, n] tensors, picklable: it travels to the workers; None: the env's own
    ``failure_margin``); start i is put in with ``reset(seed=seed + i, options={"state": x_i})``;
    ``batch`` copies per worker run in lockstep, so the policy sees batches. ``falls``: where the
    env reports ``info["fell"]``, "violation" costs such a rollout FELL, "margin" keeps the min of l
    up to its fall (the paper's failure set); a tuple of rules gives {rule: J} from the same
    rollouts. ``guard`` > 0: each copy's control is overruled where, held that many periods from
    the copy's full state, it fails (``safe_gym.guard.guarded_action``, with ``candidates`` [K, m]
    to fall back on)."""

    steps: int
    margin: object = None
    seed: int = 0
    batch: int = 64
    falls: str | tuple = "violation"
    guard: int = 0
    candidates: np.ndarray | None = None


def env_rollouts(env: gym.Env, policy, states: torch.Tensor, rollouts: CopyRollouts, *, workers: int | Ray = 2,
                 checkpoint=None, key: str | None = None, progress=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-loop rollouts through copies of the env itself, for envs whose ``state`` does not
    determine them (``partial_state``: the quadruped's x_c leaves its legs out, so a black box
    set from x_c every step would redraw them), as ``rollouts`` (a ``CopyRollouts``) says.

    Returns (the states the rollouts really started from, as read after the reset [N, n]; J [N],
    FELL where the env reported a failure l does not see, by ``rollouts.falls``).
    ``workers``: processes of this machine, or a ``reach.parallel.Ray`` (each batch a Ray task,
    the env rebuilt in the worker from its pickled form). ``checkpoint``: a file that keeps the
    finished batches (``safe_gym.rollout_log``), so a stopped run resumes where it stopped; ``key``
    names the policy in its fingerprint (``Certificate.policy_digest()``), needed with it, as is
    margin=None.
    """
    if not isinstance(rollouts, CopyRollouts):
        raise TypeError(f"rollouts must be a safe_gym.verification.CopyRollouts, got {type(rollouts).__name__}")
    steps, margin, seed, batch = rollouts.steps, rollouts.margin, rollouts.seed, rollouts.batch
    integer("steps (env steps per rollout)", steps, low=1)
    integer("batch (copies per worker)", batch, low=1)
    integer("seed", seed, low=0)
    falls, guard, candidates = rollouts.falls, rollouts.guard, rollouts.candidates
    _check_falls(falls)
    guard = check_guard(guard, env, candidates)
    states = states.double()
    parts = [(i, min(i + batch, len(states))) for i in range(0, len(states), batch)]
    jobs = [(states[a:b].numpy(), seed + a, steps) for a, b in parts]
    log = _env_log(checkpoint, key, env, states, seed, steps, batch, guard, candidates, margin, len(jobs))
    done = log.parts if log is not None else {}
    todo = [k for k in range(len(jobs)) if k not in done]
    if progress is not None and done:
        progress(sum(len(p["cost"]) for p in done.values()))
    pool, threads = None, torch.get_num_threads()  # run in process, the batches take one thread: given back after
    if not todo:
        results = iter(())
    elif isinstance(workers, Ray):  # as they finish, each kept at once: (position in todo, result)
        payload = pickle.dumps((env.unwrapped, policy, margin, guard, candidates))
        results = workers.run(_env_shard, [(jobs[k],) for k in todo], (payload,))
    elif workers <= 1 or len(todo) == 1:
        _rollout_init(pickle.dumps((env.unwrapped, policy, margin, guard, candidates)))
        results = map(_rollout_batch, (jobs[k] for k in todo))
    else:
        payload = pickle.dumps((env.unwrapped, policy, margin, guard, candidates))
        pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_rollout_init,
                                   initargs=(payload,))
        results = pool.map(_rollout_batch, [jobs[k] for k in todo])
    finished = ((todo[i], r) for i, r in results) if isinstance(workers, Ray) else zip(todo, results)
    try:
        for k, (x0, cost, down) in finished:
            done[k] = {"start": x0, "cost": cost, "fell": down}
            if log is not None:
                log.add(k, **done[k])
            if progress is not None:
                progress(len(cost))
    finally:
        if log is not None:
            log.flush()  # also when stopped: what finished is kept
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        torch.set_num_threads(threads)
    ordered = [done[k] for k in range(len(jobs))]
    return (torch.from_numpy(np.concatenate([p["start"] for p in ordered])),
            _by_rule(np.concatenate([p["cost"] for p in ordered]), np.concatenate([p["fell"] for p in ordered]),
                     falls))


def _env_log(checkpoint, key, env, states, seed, steps, batch, guard, candidates, margin, n_parts):
    """The RolloutLog of env_rollouts' batches, or None without a checkpoint."""
    if checkpoint is None:
        return None
    if not isinstance(key, str) or not key:
        raise ValueError("checkpoint= needs key=, a string naming the policy (Certificate.policy_digest())")
    if margin is not None:
        raise ValueError("checkpoint= needs the env's own failure margin (margin=None): a margin function "
                         "cannot be fingerprinted")
    spec = env.spec
    settings = {"kind": "env", "key": key, "env": None if spec is None else [spec.id, spec.kwargs],
                "env_class": type(env.unwrapped).__qualname__, "seed": seed, "steps": steps, "batch": batch,
                "guard": guard, "candidates": None if candidates is None else np.asarray(candidates).tolist()}
    return RolloutLog(checkpoint, fingerprint(settings, states.numpy()), n_parts)


_ROLLOUT: tuple | None = None
_PAYLOAD: bytes | None = None  # what _ROLLOUT was made from (a Ray worker serves many shards)


def _rollout_init(payload: bytes) -> None:
    global _ROLLOUT, _PAYLOAD
    torch.set_num_threads(1)
    _ROLLOUT, _PAYLOAD = pickle.loads(payload), payload


def _env_shard(payload: bytes, job):
    """One batch of env_rollouts as a Ray task: the env and policy unpickled once per worker."""
    if _PAYLOAD != payload:
        _rollout_init(payload)
    return _rollout_batch(job)


def _rollout_batch(args) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    env, policy, margin, guard, candidates = _ROLLOUT
    if margin is None:
        def margin(x):
            return torch.as_tensor(np.asarray(env.failure_margin(x.numpy()), dtype=np.float64))
    states, seed, steps = args
    copies = [copy.deepcopy(env) for _ in range(len(states))]
    for i, (e, s) in enumerate(zip(copies, states)):
        e.reset(seed=seed + i, options={"state": s})
    x = np.stack([e.state for e in copies])
    start = x.copy()
    cost = margin(torch.from_numpy(x)).double().numpy()
    done = np.zeros(len(x), dtype=bool)
    fell = np.zeros(len(x), dtype=bool)
    space = env.action_space
    sim, scale = copy.deepcopy(env) if guard else None, np.asarray(space.high - space.low, dtype=np.float64)
    for _ in range(steps):
        u = policy(torch.from_numpy(x)).detach().double().numpy()
        for j, e in enumerate(copies):
            if done[j]:  # a finished rollout keeps its last state: l there is already counted
                continue
            action = u[j].astype(space.dtype)
            if guard:
                action = guarded_action(sim, e.full_state, action, candidates, guard, scale)
            _, _, terminated, _, info = e.step(action)
            x[j] = e.state
            fell[j] |= bool(info.get("fell"))
            done[j] = terminated
        cost = np.minimum(cost, margin(torch.from_numpy(x)).double().numpy())  # one batched l per step
    return start, cost, fell


@dataclass(frozen=True)
class VerifySettings:
    """How a certificate is verified (METHOD.md 6.3).

    n_samples states are drawn uniformly in the certificate's box (``seed``); from each, the safe
    policy runs for the horizon through the env's black box. ``epsilons``: the violation rates to
    certify, each at confidence 1 - ``beta``; the threshold is delta at the smallest. ``rule``:
    "joint" (the paper's code: P(V > delta and unsafe) <= epsilon) or "conditional" (only the
    samples with V > delta counted, the paper's statement). ``hold``: "control_period" holds each
    safe action for the env's control period (what the filter does), "step" recomputes it every
    black-box step, "paper" every 2.5 ms from V at the rollout's time-to-go (envs with a
    closed-form black box and values with time, DeepReach's, only). ``falls`` (envs that report
    ``info["fell"]``, rolled out through env copies): "violation" counts a fall as unsafe whatever
    V, "margin" judges the rollout by l alone (the paper's failure set). ``guard`` (envs rolled
    out through env copies): the safe policy is overruled where its command, held ``guard``
    periods from the copy's full state, fails (``safe_gym.guard``), as the filter's
    ``CertificateAction(guard=)`` does.
    """

    n_samples: int = 300_000
    epsilons: tuple[float, ...] = (1e-2, 1e-3)
    beta: float = 1e-10
    rule: str = "joint"
    seed: int = 0
    hold: str = "control_period"
    falls: str = "violation"
    guard: int = 0


def verify(cert: Certificate, env: gym.Env, settings: VerifySettings | None = None, *, checkpoint=None,
           samples: tuple | None = None, rollout_seconds: float | None = None,
           progress: bool = True, backend="local") -> Certificate:
    """A verified copy of ``cert``: its threshold delta at the smallest epsilon (0 where no rollout
    fails above any V), its epsilon and beta set, the results in ``.verification`` and its
    provenance. ``cert`` itself is left as it was.

    Too few samples to certify an epsilon raise ValueError before any rollout (or after them,
    under the conditional rule). ``checkpoint``: a file keeping the rollouts as they finish
    (``safe_gym.rollout_log``): a stopped verification resumes from it, a finished one reads its
    rollouts back; a file from other states, settings or another policy is refused.
    ``backend``: where the rollouts run: "local" (this process; env copies in 2 processes) or
    "ray" / a ``reach.parallel.Ray(workers=, address=)``: each shard of rollouts a Ray task.
    The same seed gives the same rollouts, delta and mu on either, bit for bit.
    ``samples``: (V, J, hold_steps) from ``rollout_samples`` with these settings, to verify from
    rollouts already run (both fall rules from one set of rollouts: ``rollout_samples(...,
    falls=FALLS)``, then each rule's J here); ``rollout_seconds``: what they took.

    >>> import gymnasium as gym, safe_gym
    >>> env = gym.make("safe_gym/Bicycle-v0")
    >>> cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((9, 9, 5, 9, 5)), verify=False,
    ...                                     progress=False)
    >>> settings = safe_gym.VerifySettings(n_samples=20_000, epsilons=(1e-2,))
    >>> checked = safe_gym.verify(cert, env, settings, progress=False)
    >>> cert.epsilon is None, checked.epsilon, checked.threshold == checked.verification[0].delta
    (True, 0.01, True)
    """
    settings = settings or VerifySettings()
    if not isinstance(settings, VerifySettings):
        raise TypeError(f"settings must be a VerifySettings, got {type(settings).__name__}")
    if not isinstance(cert, Certificate):
        raise TypeError(f"cert must be a safe_gym.Certificate, got {type(cert).__name__}")
    env_instance("env", env)
    as_executor(backend)  # an unknown backend fails before the binding and the rollouts
    cert = cert.copy(env)  # verified as a copy bound to env: the caller's certificate stays as it was
    n_samples, epsilons, beta, rule, seed, hold, falls, guard = (
        settings.n_samples, settings.epsilons, settings.beta, settings.rule, settings.seed, settings.hold,
        settings.falls, settings.guard)
    env_instance("env", env)
    n_samples, seed, guard = integer("n_samples", n_samples, low=1), integer("seed", seed, low=0), \
        integer("guard (control periods)", guard, low=0)
    if np.ndim(epsilons) != 1 or len(epsilons) == 0:
        raise ValueError(f"epsilons must be a non-empty sequence of rates in (0, 1), got {epsilons!r}")
    epsilons = tuple(number(f"epsilons[{i}]", e, low=0, high=1, low_open=True, high_open=True)
                     for i, e in enumerate(epsilons))
    beta = number("beta", beta, low=0, high=1, low_open=True, high_open=True)
    if rollout_seconds is not None:
        number("rollout_seconds", rollout_seconds, low=0)
    if checkpoint is not None:
        check_checkpoint(checkpoint)
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    for eps in epsilons:  # checked before the rollouts, not after them
        if max_violations(n_samples, eps, beta) < 0:
            raise ValueError(f"n_samples={n_samples} cannot certify epsilon={eps:g} at beta={beta:g}: even 0 "
                             f"violations need {zero_violation_samples(eps, beta):,} samples")
    if hold not in HOLDS:
        raise ValueError(f"hold must be one of {HOLDS}, got {hold!r}")
    started = time.perf_counter()
    check_guard(guard, env, ())  # a bad number fails here, also for samples run already
    if falls not in FALLS:
        raise ValueError(f"falls must be one of {FALLS}, got {falls!r}")
    if samples is not None and checkpoint is not None:
        raise ValueError("samples= are rollouts run already; checkpoint= is for rollouts this call runs: pass one")
    if samples is None:
        values, costs, hold_steps = rollout_samples(cert, env, settings, checkpoint=checkpoint, backend=backend,
                                                    progress=progress)
        if checkpoint is not None:  # the time of every run that worked on these rollouts
            started = time.perf_counter() - (seconds_in(checkpoint) or 0.0)
    else:
        values, costs, hold_steps = samples
        if len(values) != n_samples or len(costs) != n_samples:
            raise ValueError(f"samples holds {len(values)} values and {len(costs)} costs; n_samples is {n_samples}")
        started -= rollout_seconds or 0.0
    results = [select_delta(values.numpy(), costs.numpy(), eps, beta, rule) for eps in epsilons]
    strictest = min(results, key=lambda r: r.epsilon)
    if strictest.delta == math.inf:  # the conditional rule's count can fall short: keep the old threshold
        raise ValueError(f"too few of the {n_samples:,} samples counted under rule={rule!r} to certify "
                         f"epsilon={strictest.epsilon:g}: the certificate is left as it was; verify with more samples")
    # No violation above any V (delta = -inf): every sampled state is certified; the filter keeps
    # the value's own safe set, V >= 0, rather than a threshold that would never intervene.
    threshold = 0.0 if strictest.delta == -math.inf else float(strictest.delta)
    record = {"rule": rule, "n_samples": n_samples, "seed": seed, "hold_steps": hold_steps, "falls": falls,
              "guard": int(guard), "seconds": time.perf_counter() - started, "results": [r.to_json() for r in results]}
    cert._verified(threshold, strictest.epsilon, beta, record)  # our own copy: no second one
    return cert
