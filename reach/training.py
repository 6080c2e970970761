"""Supervised fitting of a small network: validation split, early stopping,
cosine learning rate, seeded, and checkpointed so that an interrupted training
resumes where it stopped (the same seed gives the same weights either way)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm.auto import tqdm

from reach._digest import tensor_digest
from reach._files import check_file_target, checkpoint_metadata, replace_atomically

__all__ = ["FitSettings", "fit", "load_checkpoint", "save_checkpoint", "without_default_devices"]

Loss = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]  # (pred, target, weight) -> [B]


@dataclass(frozen=True)
class FitSettings:
    """epochs, batch_size, lr (Adam; cosine decay to lr * final_lr_fraction),
    val_fraction (held out, never trained on), patience (epochs without a better
    validation loss before stopping), seed; device (a torch device name, "cuda" say:
    where the network and its data go to train; None: where the network is). The
    device is not part of what a checkpoint belongs to: a fit resumes on another."""

    epochs: int = 50
    batch_size: int = 1024
    lr: float = 1e-3
    final_lr_fraction: float = 0.01
    val_fraction: float = 0.05
    patience: int = 10
    seed: int = 0
    device: str | None = None

    def __post_init__(self) -> None:
        if self.device is not None:
            try:
                torch.device(self.device)
            except (RuntimeError, TypeError) as err:
                raise ValueError(f"device must name a torch device ('cpu', 'cuda', 'cuda:1'), got {self.device!r}") \
                    from err
        if self.epochs < 1 or self.batch_size < 1 or self.patience < 1:
            raise ValueError("epochs, batch_size and patience must be positive")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


def without_default_devices(data: dict) -> dict:
    """A settings object's ``asdict`` with each fit's ``device`` left out where it is None (the
    default): a device says where a network trains, not what it is, and certificates made before
    the field existed record their settings without it."""
    out = {}
    for key, value in data.items():
        if isinstance(value, dict) and "device" in value and value["device"] is None:
            value = {k: v for k, v in value.items() if k != "device"}
        out[key] = value
    return out


def fit(model: nn.Module, inputs: torch.Tensor, targets: torch.Tensor, loss: Loss, settings: FitSettings,
        weights: torch.Tensor | None = None, *, checkpoint=None, progress: bool = True,
        desc: str = "training") -> dict:
    """Train ``model`` in place on (inputs [N, d], targets [N, k]); returns the history.

    loss(pred, target, weight) gives a per-sample loss [B]; ``weights`` [N]
    (default 1) scale each sample. The model ends with the weights of its best
    validation epoch. ``checkpoint``: a file written atomically after every
    epoch; a fit finding one made with the same settings and data resumes.
    The history's ``seconds`` is the epochs' time over every run of the fit,
    ``resumed_seconds`` the part before this one (a resumed pipeline adds it to its clock).
    With ``settings.device`` the model and the data move there and the model stays there.
    """
    n = inputs.shape[0]
    if targets.shape[0] != n or (weights is not None and weights.shape[0] != n):
        raise ValueError(f"inputs, targets and weights must have the same number of rows ({n})")
    if n < 2:
        raise ValueError("need at least 2 samples (one to train on, one to validate)")
    device = torch.device(settings.device) if settings.device else next(model.parameters()).device
    model.to(device)
    weights = torch.ones(n, dtype=inputs.dtype) if weights is None else weights
    inputs, targets, weights = (t.to(device) for t in (inputs, targets, weights))
    val, train = (rows.to(device) for rows in validation_split(n, settings))
    n_val = len(val)
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr)
    state = {"epoch": 0, "best": math.inf, "best_epoch": -1, "history": []}
    best = {k: v.detach().clone() for k, v in model.state_dict().items()}
    tag = _tag(settings, inputs, targets, weights)
    if checkpoint and Path(checkpoint).exists():
        state, best = load_checkpoint(checkpoint, tag, model, opt)
    resumed = float(state.get("seconds", 0.0))  # the epochs' time in earlier runs (0 for older checkpoints)
    state["seconds"] = resumed
    bar = tqdm(total=settings.epochs, initial=state["epoch"], disable=not progress, desc=desc, unit="epoch")
    while state["epoch"] < settings.epochs and state["epoch"] - state["best_epoch"] <= settings.patience:
        epoch, epoch_started = state["epoch"], time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = _cosine(settings, epoch)
        gen = torch.Generator().manual_seed(int(np.random.SeedSequence([settings.seed, epoch]).generate_state(1)[0]))
        shuffled = train[torch.randperm(len(train), generator=gen).to(device)]
        model.train()
        total = 0.0
        for i in range(0, len(shuffled), settings.batch_size):
            idx = shuffled[i:i + settings.batch_size]
            batch_loss = loss(model(inputs[idx]), targets[idx], weights[idx]).mean()
            opt.zero_grad(set_to_none=True)
            batch_loss.backward()
            opt.step()
            total += float(batch_loss.detach()) * len(idx)
        val_loss = evaluate_loss(model, inputs[val], targets[val], weights[val], loss)
        state["history"].append({"epoch": epoch, "train_loss": total / len(shuffled), "val_loss": val_loss})
        if val_loss < state["best"]:
            state["best"], state["best_epoch"] = val_loss, epoch
            best = {k: v.detach().clone() for k, v in model.state_dict().items()}
        state["epoch"] = epoch + 1
        state["seconds"] += time.perf_counter() - epoch_started
        if checkpoint:
            save_checkpoint(checkpoint, tag, model, opt, state, best)
        bar.update(1)
        bar.set_postfix(train=f"{total / len(shuffled):.3g}", val=f"{val_loss:.3g}")
    bar.close()
    model.load_state_dict(best)
    model.eval()
    return {"best_val_loss": state["best"], "best_epoch": state["best_epoch"], "epochs_run": state["epoch"],
            "history": state["history"], "n_train": len(train), "n_val": n_val,
            "seconds": state["seconds"], "resumed_seconds": resumed}


def validation_split(n: int, settings: FitSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """(held-out, trained-on) row indices of ``fit`` on n samples: a seeded shuffle."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(settings.seed))
    n_val = max(1, int(round(n * settings.val_fraction)))
    return order[:n_val], order[n_val:]


@torch.no_grad()
def evaluate_loss(model: nn.Module, inputs, targets, weights, loss: Loss, batch: int = 65536) -> float:
    model.eval()
    total = sum(float(loss(model(inputs[i:i + batch]), targets[i:i + batch], weights[i:i + batch]).sum())
                for i in range(0, inputs.shape[0], batch))
    return total / inputs.shape[0]


def _cosine(s: FitSettings, epoch: int) -> float:
    low = s.lr * s.final_lr_fraction
    return low + (s.lr - low) * 0.5 * (1 + math.cos(math.pi * epoch / max(1, s.epochs - 1)))


def _tag(settings, inputs, targets, weights) -> str:
    digests = [tensor_digest(t) for t in (inputs, targets, weights)]
    kept = {k: v for k, v in asdict(settings).items() if k != "device"}  # a fit resumes on another device
    return json.dumps({"settings": kept, "shape": list(inputs.shape), "digests": digests},
                      sort_keys=True)


def save_checkpoint(path, tag: str, model: nn.Module, opt: torch.optim.Optimizer, state: dict,
                    extra: dict[str, torch.Tensor] | None = None) -> None:
    """Model, optimiser, a JSON-able ``state`` and ``extra`` tensors in one
    safetensors file, written atomically; ``tag`` names the training it belongs to."""
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tensors.update({f"extra.{k}": v.detach().cpu().contiguous() for k, v in (extra or {}).items()})
    groups = opt.state_dict()
    for pid, s in groups["state"].items():
        for k, v in s.items():
            tensors[f"opt.{pid}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous()
    meta = {"tag": tag, "state": json.dumps(state), "param_groups": json.dumps(groups["param_groups"])}
    path = Path(path)
    replace_atomically(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))


def load_checkpoint(path, tag: str, model: nn.Module, opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    """Restore ``save_checkpoint``'s model and optimiser in place; returns (state, extra).
    Raises ValueError if the file belongs to another training."""

    path = check_file_target(path, "checkpoint")
    meta = checkpoint_metadata(path, "training checkpoint")
    if meta.get("tag") != tag:
        raise ValueError(f"checkpoint {path} belongs to another training (settings or data differ); "
                         f"delete it or pass another path")
    tensors = load_file(str(path))
    device = next(model.parameters()).device
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    extra = {k[6:]: v for k, v in tensors.items() if k.startswith("extra.")}
    opt_state: dict = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            opt_state.setdefault(int(pid), {})[name] = v if name == "step" else v.to(device)
    opt.load_state_dict({"state": opt_state, "param_groups": json.loads(meta["param_groups"])})
    return json.loads(meta["state"]), extra
