"""Input validation shared by the public functions of ``reach``: every error
names the argument and says what shape or value was expected."""

from __future__ import annotations

import torch


def as_batch(name: str, t, dim: int, *, finite: bool = True) -> torch.Tensor:
    """Return ``t`` as a [B, dim] floating tensor, or raise ValueError naming ``name``.

    A tensor is passed through unchanged (same device, dtype and memory); other
    array-likes are converted with ``torch.as_tensor``.
    """
    if not isinstance(t, torch.Tensor):
        t = torch.as_tensor(t)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    if t.ndim != 2 or t.shape[1] != dim:
        raise ValueError(f"{name} must have shape [B, {dim}], got {tuple(t.shape)}")
    if finite:
        check_finite(name, t)
    return t


def check_finite(name: str, t: torch.Tensor) -> None:
    """Raise ValueError if ``t`` holds NaN or infinity, naming the first bad row."""
    bad = ~torch.isfinite(t)
    if bad.any():
        row = int(bad.reshape(t.shape[0], -1).any(dim=1).nonzero()[0, 0]) if t.ndim else 0
        raise ValueError(f"{name} contains NaN or infinite values (first at row {row})")


def check_same_batch(**tensors: torch.Tensor) -> None:
    """Raise ValueError unless all tensors share their first dimension."""
    sizes = {k: v.shape[0] for k, v in tensors.items()}
    if len(set(sizes.values())) > 1:
        desc = ", ".join(f"{k}: {n}" for k, n in sizes.items())
        raise ValueError(f"batch sizes differ ({desc}); pass one row per state")
