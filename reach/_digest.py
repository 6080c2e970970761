"""Exact fingerprints of tensors, for the checkpoints a run resumes from.

Why bytes and not sums: a sum of many floats depends on the reduction order,
and torch's order depends on the number of threads, so a checkpoint written
with two threads was refused as "another training" by a resume with one. A
hash of the bytes is the same for the same numbers however they are read,
and differs for any change, even of one unit in the last place.
"""

from __future__ import annotations

import hashlib

import torch


def tensor_digest(t) -> str | None:
    """sha256 of ``t``'s values as contiguous float64 on the CPU (None for None)."""
    if t is None:
        return None
    t = torch.as_tensor(t).detach().cpu()
    if t.is_floating_point() or t.is_complex():
        t = t.double()
    return hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()
