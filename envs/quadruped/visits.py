"""States the walking body visits, each with its transitions under the six commands.

The paper's data collection (METHOD.md 9): walk under random commands (a new
one, uniform in the command box, every ``period`` seconds), record the full
state every ``dt`` = 0.1 s, and from each recorded state branch once per
command of ``COMMANDS``, holding it for ``dt``. The branches give Ham-NN's and
Ham-CA's flows and the autoencoder's transition pairs. A run that falls ends
there; the first second of each run (the drop onto the legs) is not recorded.

Chunks of runs go to ``out_dir`` as safetensors files, written atomically and
seeded by (seed, chunk): an interrupted collection resumes with no chunk lost
or duplicated, and the same arguments give the same arrays.
"""

from __future__ import annotations

import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file
from tqdm import tqdm

from envs._files import replace_atomically
from envs.quadruped.body import FULL_DIM
from envs.quadruped.locomotion import COMMAND_HIGH, COMMAND_LOW
from envs.quadruped.policy import POLICY_FILE, LowLevelPolicy
from envs.quadruped.walker import Walker

__all__ = ["COMMANDS", "CORNERS", "VisitSettings", "collect_visits", "collection_seconds", "condensed_visits",
           "load_visits"]

# The paper's six commands (v in {high, 0} x yaw rate in {-high, 0, high}), in our command box.
COMMANDS = np.array([[COMMAND_HIGH[0], COMMAND_LOW[1]], [COMMAND_HIGH[0], 0.0], [COMMAND_HIGH[0], COMMAND_HIGH[1]],
                     [COMMAND_LOW[0], COMMAND_LOW[1]], [COMMAND_LOW[0], 0.0], [COMMAND_LOW[0], COMMAND_HIGH[1]]])
CORNERS = (0, 2, 3, 5)  # Ham-CA's four corner commands
SETTLE = 1.0  # seconds of each run not recorded


def _run_chunk(args) -> tuple[int, int]:
    out_dir, chunk, settings = args
    path = Path(out_dir) / f"visits_{chunk:05d}.safetensors"
    if path.exists():
        return chunk, 0
    started = time.perf_counter()
    rng = np.random.default_rng(np.random.SeedSequence([settings["seed"], chunk]))
    walker = Walker(LowLevelPolicy.load(settings["policy"]))
    dt, period, steps = settings["dt"], settings["period"], settings["steps_per_run"]
    n_dt, per_command = walker.policy_steps(dt), round(period / dt)
    low, high = np.array(COMMAND_LOW), np.array(COMMAND_HIGH)
    commands = np.array(settings["commands"])
    states, nexts, fells, current = [], [], [], []
    for _ in range(settings["runs_per_chunk"]):
        walker.body.stand(rng)
        walker.walk(np.zeros(2), walker.policy_steps(SETTLE))
        command = rng.uniform(low, high)
        for k in range(steps):
            if k % per_command == 0:
                command = rng.uniform(low, high)
            full = walker.body.get_full()
            branch, fell = [], []
            for c in commands:
                walker.body.set_full(full)
                fell.append(walker.walk(c, n_dt))
                branch.append(walker.body.get_full())
            walker.body.set_full(full)
            states.append(full)
            nexts.append(np.stack(branch))
            fells.append(fell)
            current.append(command)
            if walker.walk(command, n_dt):
                break
    arrays = {"full": np.stack(states), "next": np.stack(nexts), "fell": np.array(fells, np.uint8),
              "command": np.stack(current)}
    seconds = f"{time.perf_counter() - started:.3f}"  # the chunk's own clock survives a resumed collection
    meta = {"fingerprint": settings["fingerprint"], "seconds": seconds}
    replace_atomically(path, lambda tmp: save_file(arrays, str(tmp), metadata=meta))
    return chunk, len(states)


@dataclass(frozen=True)
class VisitSettings:
    """How much walking a collection records: ``n_chunks`` files of ``runs_per_chunk`` runs of
    ``steps_per_run`` recorded states ``dt`` seconds apart, a new random command every
    ``period`` seconds; chunk c is seeded by (``seed``, c)."""

    n_chunks: int = 40
    runs_per_chunk: int = 5
    steps_per_run: int = 200
    seed: int = 0
    dt: float = 0.1
    period: float = 2.0

    def __post_init__(self) -> None:
        counts = (self.n_chunks, self.runs_per_chunk, self.steps_per_run)
        if any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in counts) or \
                isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"n_chunks, runs_per_chunk and steps_per_run must be integers >= 1 and seed >= 0, "
                             f"got {counts} and {self.seed!r}")
        if not all(isinstance(s, (int, float)) and s > 0 and s != float("inf") for s in (self.dt, self.period)):
            raise ValueError(f"dt and period must be positive finite seconds, got {self.dt!r}, {self.period!r}")


def collect_visits(out_dir, settings: VisitSettings | None = None, *, workers: int = 2, policy_path=None,
                   progress: bool = True) -> dict:
    """Collect (or finish collecting) into ``out_dir`` as ``settings`` (a ``VisitSettings``) say,
    in ``workers`` processes, walking with the policy file ``policy_path`` (default: the shipped
    one); returns ``load_visits(out_dir)``."""
    given = settings or VisitSettings()
    if not isinstance(given, VisitSettings):
        raise TypeError(f"settings must be an envs.quadruped.visits.VisitSettings, got {type(given).__name__}")
    n_chunks, runs_per_chunk, steps_per_run = given.n_chunks, given.runs_per_chunk, given.steps_per_run
    seed, dt, period = given.seed, given.dt, given.period
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    policy = Path(policy_path or POLICY_FILE)
    settings = {"seed": seed, "dt": dt, "period": period, "steps_per_run": steps_per_run,
                "runs_per_chunk": runs_per_chunk, "commands": COMMANDS.tolist(), "policy": str(policy)}
    digest = hashlib.sha256(policy.read_bytes()).hexdigest()[:16]
    settings["fingerprint"] = json.dumps({**{k: v for k, v in settings.items() if k != "policy"},
                                          "policy_sha": digest}, sort_keys=True)
    manifest = out_dir / "manifest.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if old["fingerprint"] != settings["fingerprint"]:
            raise ValueError(f"{out_dir} holds a collection with other settings; use another directory")
    else:
        text = json.dumps({"fingerprint": settings["fingerprint"], "n_chunks": n_chunks})
        replace_atomically(manifest, lambda tmp: tmp.write_text(text))
    jobs = [(str(out_dir), c, settings) for c in range(n_chunks)]
    bar = tqdm(total=n_chunks, disable=not progress, desc="visits", unit="chunk")
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        for _ in pool.map(_run_chunk, jobs):
            bar.update(1)
    bar.close()
    return load_visits(out_dir)


def load_visits(out_dir) -> dict:
    """full [N, 40], next [N, 6, 40] (one per command of COMMANDS), fell [N, 6], command [N, 2]."""
    out_dir = Path(out_dir)
    manifest = json.loads((out_dir / "manifest.json").read_text())
    parts = []
    for c in range(manifest["n_chunks"]):
        path = out_dir / f"visits_{c:05d}.safetensors"
        if not path.exists():
            raise ValueError(f"{path} is missing: run collect_visits again with the same arguments")
        parts.append(load_file(str(path)))
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    if out["full"].shape[1] != FULL_DIM:
        raise ValueError(f"{out_dir} holds states of {out['full'].shape[1]} numbers, not {FULL_DIM}")
    return out


def collection_seconds(out_dir, workers: int = 2) -> float:
    """The collection's cost in wall seconds, however often it was resumed: the chunks' own
    seconds summed over ``workers`` (what an uninterrupted collection on that many takes).
    Chunks written before the chunks kept a clock count 0."""
    out_dir = Path(out_dir)
    total = 0.0
    for path in sorted(out_dir.glob("visits_*.safetensors")):
        with safe_open(str(path), "np") as f:
            total += float((f.metadata() or {}).get("seconds", 0.0))
    return total / max(int(workers), 1)


def condensed_visits(visits: dict, encoder, frame: str = "torso") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x_c of the visited states [N, 8], of their successors [N, 6, 8], and the mask
    [N] of states none of whose branches fell (the ones to learn from); ``frame``: the
    walking policy's (``Walker.frame``)."""
    from envs.quadruped.body import Body
    from envs.quadruped.latent import features, rigid_part

    body = Body()
    full, nxt = visits["full"], visits["next"]
    feats = np.stack([features(body, f, frame) for f in full])
    feats_next = np.stack([[features(body, f, frame) for f in row] for row in nxt])
    x = np.concatenate([rigid_part(full, frame), encoder.encode(feats)], 1)
    z_next = encoder.encode(feats_next.reshape(-1, feats.shape[1])).reshape(len(full), nxt.shape[1], -1)
    x_next = np.concatenate([rigid_part(nxt, frame), z_next], 2)
    return x, x_next, ~visits["fell"].astype(bool).any(1)
