"""A verification's rollouts, kept as they finish so that a stopped verification resumes.

A verification of the quadruped runs 40,000 rollouts through env copies for the
better part of an hour; one stopped at 95 % used to start again from nothing. The
rollouts are cut into parts (the workers' batches, or chunks of states for a
closed-form black box); the finished parts live in one safetensors file, rewritten
atomically (a temporary file, then a rename) at most every ``every`` seconds and at
the end. The file carries a fingerprint of everything the rollouts depend on
(states, seed, settings, the policy's digest); a file with another fingerprint is
refused, not mixed in. An unreadable file (never written whole: the rename is
atomic) counts as absent. The finished file stays: rerunning the same verification
reads its rollouts back instead of running them.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from reach._files import check_file_target, checkpoint_metadata, replace_atomically

__all__ = ["RolloutLog", "check_checkpoint", "fingerprint", "seconds_in"]

FORMAT = "safe-gym-rollouts-1"


def fingerprint(settings: dict, *arrays: np.ndarray) -> str:
    """SHA-256 of JSON ``settings`` and the bytes of ``arrays`` (the start states)."""
    h = hashlib.sha256(json.dumps(settings, sort_keys=True, default=repr).encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def check_checkpoint(path) -> Path:
    """Refuse, before any rollout, a checkpoint path that is a folder, lies under a file, or holds
    a file that is not a rollouts file (perhaps the user's: never overwritten)."""
    path = check_file_target(path, "checkpoint")
    if path.exists():
        if checkpoint_metadata(path, "rollouts file").get("format") != FORMAT:
            raise ValueError(f"checkpoint {path} exists and is not a rollouts file; nothing of yours is "
                             "overwritten: pass another path, or delete it")
    return path


class RolloutLog:
    """Finished parts ``{k: {name: array}}`` of one set of rollouts, in ``path``."""

    def __init__(self, path: str | os.PathLike, fingerprint: str, n_parts: int, every: float = 30.0):
        self.path, self.key, self.n_parts, self.every = Path(path), fingerprint, n_parts, every
        self.seconds = 0.0  # spent on these rollouts by earlier runs, from the file
        self.parts: dict[int, dict[str, np.ndarray]] = self._read()
        self._started = self._saved = time.monotonic()
        self._unsaved = False

    def _read(self) -> dict[int, dict[str, np.ndarray]]:
        check_file_target(self.path, "checkpoint")
        if not self.path.exists():
            return {}
        meta = checkpoint_metadata(self.path, "rollouts file")
        with safe_open(str(self.path), framework="pt") as f:
            tensors = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118 - not a mapping
        if meta.get("format") != FORMAT or meta.get("fingerprint") != self.key:
            raise ValueError(f"{self.path} holds rollouts of another verification (other states, settings or "
                             f"policy); pass another checkpoint file or delete it")
        self.seconds = float(meta.get("seconds", 0.0))
        parts: dict[int, dict[str, np.ndarray]] = {}
        for name, t in tensors.items():
            k, field = name.split(".", 1)
            parts.setdefault(int(k), {})[field] = t.numpy()
        return {k: v for k, v in parts.items() if 0 <= k < self.n_parts}

    def add(self, k: int, **arrays: np.ndarray) -> None:
        """Record part ``k``; written if ``every`` seconds have passed since the last write."""
        self.parts[k] = {name: np.ascontiguousarray(a) for name, a in arrays.items()}
        self._unsaved = True
        if time.monotonic() - self._saved >= self.every:
            self.flush()

    def flush(self) -> None:
        if not self._unsaved:
            return
        tensors = {f"{k}.{name}": torch.from_numpy(a.copy()) for k, part in self.parts.items()
                   for name, a in part.items()}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        seconds = self.seconds + time.monotonic() - self._started  # every run's time on them
        meta = {"format": FORMAT, "fingerprint": self.key, "seconds": repr(seconds)}
        replace_atomically(self.path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))
        self._saved, self._unsaved = time.monotonic(), False


def seconds_in(path: str | os.PathLike) -> float | None:
    """The seconds every run spent on the rollouts kept in ``path`` (None if none are)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception:  # noqa: BLE001 - no file, or not a whole one
        return None
    return float(meta["seconds"]) if meta.get("format") == FORMAT and "seconds" in meta else None
