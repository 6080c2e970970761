"""The condensed state x_c = (p_x, p_y, yaw, v_x, v_y, yaw_rate, z_1, z_2).

The first six are read off the torso; z is a 2-D summary of the fast part of
the state (gait phase, leg configuration) by an autoencoder trained on visited
states, as in the paper (METHOD.md 9): input ``FEATURES`` = 22 numbers (the 4
foot contacts, the last command, 0.1 x the 8 joint angles, 0.1 x the 8 joint
rates), encoder 22 -> 128 -> 64 -> 16 -> 2 and decoder back (ReLU), loss
MSE(x, x^) + MSE(x', x^') + 0.3 (MSE(z, z') + |z|^2 + |z'|^2) with x' the state
0.1 s later under one of the six commands, drawn at random: the z of a state
and of its successor stay close (a slow coordinate) and near 0. Two warm-up
epochs see only contacts and command (the joints zeroed), then the joints
come in with the learning rate reset (1e-3 then 1e-4, x0.9 per epoch).

Under a travel-frame policy (``envs.quadruped.locomotion``) the robot walks along a
travel heading psi, the torso free to face anywhere: x_c's heading is psi, its
velocities are along and across psi, and its yaw rate is psi's, the last commanded
one. The angle a = psi - yaw of the torso is then part of the fast state: the
autoencoder also reads (cos a, sin a) (``FEATURES`` + 2 numbers), and for a policy
with quarter turns (``envs.quadruped.quarter_turn``) it reads the body as the policy
does, its legs relabelled so that |a| <= 45 degrees.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs.quadruped import quarter_turn
from envs.quadruped._files import load_arrays, save_arrays
from envs.quadruped.body import HEADING, NQ, Body, heading_frame_velocity, yaw_of

__all__ = ["CONDENSED_NAMES", "FEATURES", "FRAMES", "LATENT_FILE", "TRAVEL_LATENT_FILE", "Autoencoder", "condensed",
           "features", "feature_count", "rigid_part", "train_autoencoder"]

CONDENSED_NAMES = ("px", "py", "yaw", "vx", "vy", "yaw_rate", "z1", "z2")
FEATURES = 4 + 2 + 8 + 8
LATENT_FILE = Path(__file__).with_name("data") / "latent.safetensors"
TRAVEL_LATENT_FILE = LATENT_FILE.with_name("travel_latent.safetensors")  # for policy.TRAVEL_POLICY_FILE
JOINTS = slice(4 + 2, 4 + 2 + 16)  # the joint part of a feature vector
# How a low-level policy reads its command (``envs.quadruped.walker.Walker.frame``).
FRAMES = ("torso", "travel", "quarters")


def feature_count(frame: str = "torso") -> int:
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    return FEATURES if frame == "torso" else FEATURES + 2


def features(body: Body, full, frame: str = "torso") -> np.ndarray:
    """The autoencoder's input for one full state (sets ``body`` to it)."""
    feature_count(frame)
    body.set_full(full)
    full = np.asarray(full, np.float64)
    contacts, joints, rates = body.contacts(), full[7:NQ], full[NQ + 6:NQ + 14]
    if frame == "torso":
        return np.concatenate([contacts, full[-2:], 0.1 * joints, 0.1 * rates])
    a = full[HEADING] - body.yaw()
    if frame == "quarters":  # the legs as the policy sees them: renamed k places round the torso
        k = int(np.mod(np.rint(a / (math.pi / 2)), 4))
        for _ in range(k):
            contacts, joints, rates = np.roll(contacts, -1), quarter_turn.joints(joints), quarter_turn.joints(rates)
        a -= k * math.pi / 2
    return np.concatenate([contacts, full[-2:], 0.1 * joints, 0.1 * rates, [math.cos(a), math.sin(a)]])


def rigid_part(full, frame: str = "torso") -> np.ndarray:
    """(p_x, p_y, yaw, v_x, v_y, yaw_rate) of full states [..., 40]: the torso's yaw,
    velocities in its heading frame and yaw rate; under a travel-frame policy the travel
    heading, velocities along and across it, and its rate (the last commanded yaw rate)."""
    travel = feature_count(frame) != FEATURES
    full = np.asarray(full, np.float64)
    flat = full.reshape(-1, full.shape[-1])
    out = np.empty((len(flat), 6))
    for i, f in enumerate(flat):
        w, x, y, z = f[3:7] / np.linalg.norm(f[3:7])
        if travel:
            heading, rate = f[HEADING], f[-1]
        else:
            heading = yaw_of((w, x, y, z))
            # world-z row of the rotation matrix, applied to the body angular velocity
            row = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
            rate = row @ f[NQ + 3:NQ + 6]
        vx, vy = heading_frame_velocity(heading, f[NQ], f[NQ + 1])
        out[i] = (f[0], f[1], heading, vx, vy, rate)
    return out.reshape(*full.shape[:-1], 6)


class Autoencoder(torch.nn.Module):
    def __init__(self, n_in: int = FEATURES, n_latent: int = 2) -> None:
        super().__init__()
        sizes = [n_in, 128, 64, 16, n_latent]
        self.encoder = _stack(sizes)
        self.decoder = _stack(sizes[::-1])

    def forward(self, x):
        z = self.encoder(x)
        return z, self.decoder(z)

    @torch.no_grad()
    def encode(self, feats) -> np.ndarray:
        return self.encoder(torch.as_tensor(np.asarray(feats), dtype=torch.float32)).double().numpy()

    def fingerprint(self) -> str:
        """A digest of the weights (as ``LowLevelPolicy.fingerprint``: certificates record it)."""
        h = hashlib.sha256()
        for k, v in self.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().cpu().numpy().tobytes())
        return h.hexdigest()[:16]

    def save(self, path, **meta) -> None:
        save_arrays(path, {k: v.detach().numpy().copy() for k, v in self.state_dict().items()}, meta)

    @classmethod
    def load(cls, path=None) -> Autoencoder:
        path = Path(path or LATENT_FILE)
        if not path.exists():
            raise FileNotFoundError(f"no autoencoder at {path}: train one with train_autoencoder")
        arrays, meta = load_arrays(path, "autoencoder", ("encoder.0.weight",))
        model = cls(arrays["encoder.0.weight"].shape[1])
        try:
            model.load_state_dict({k: torch.from_numpy(v) for k, v in arrays.items()})
        except RuntimeError as e:
            raise ValueError(f"{path} is not a saved autoencoder of this shape ({e})") from None
        model.meta = meta
        return model.eval()


def _stack(sizes) -> torch.nn.Sequential:
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(torch.nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(torch.nn.ReLU())
    return torch.nn.Sequential(*layers)


def condensed(body: Body, encoder: Autoencoder, full, frame: str = "torso") -> np.ndarray:
    """x_c [8] of one full state (sets ``body`` to it)."""
    return np.concatenate([rigid_part(full, frame), encoder.encode(features(body, full, frame)[None])[0]])


def train_autoencoder(x: np.ndarray, x_next: np.ndarray, epochs: int = 30, batch: int = 10_000, seed: int = 0,
                      warmup: int = 2, progress: bool = True) -> tuple[Autoencoder, dict]:
    """x [N, F] features of visited states, x_next [N, K, F] of their K successors."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = Autoencoder(x.shape[1])
    x = torch.as_tensor(x, dtype=torch.float32)
    x_next = torch.as_tensor(x_next, dtype=torch.float32)
    history = []
    opt = None
    for epoch in tqdm(range(epochs), disable=not progress, desc="autoencoder", unit="epoch"):
        if epoch in (0, warmup):  # the lr restarts when the joints come in
            opt = torch.optim.Adam(model.parameters(), lr=1e-3 if epoch == 0 else 1e-4, weight_decay=1e-8)
            start = epoch
        for group in opt.param_groups:
            group["lr"] = (1e-3 if start == 0 else 1e-4) * 0.9 ** (epoch - start)
        order = torch.randperm(len(x), generator=gen)
        pick = torch.randint(x_next.shape[1], (len(x),), generator=gen)
        total = 0.0
        for i in range(0, len(x), batch):
            idx = order[i:i + batch]
            a, b = x[idx].clone(), x_next[idx, pick[idx]].clone()
            if epoch < warmup:
                a[:, JOINTS], b[:, JOINTS] = 0.0, 0.0
            loss = _loss(model, a, b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        history.append(total / len(x))
    with torch.no_grad():
        z = model.encoder(x)
        info = {"loss": history, "z_low": z.amin(0).tolist(), "z_high": z.amax(0).tolist(),
                "z_q01": torch.quantile(z[:100_000], 0.01, dim=0).tolist(),
                "z_q99": torch.quantile(z[:100_000], 0.99, dim=0).tolist(),
                "reconstruction_rmse": math.sqrt(float(((model.decoder(z) - x) ** 2).mean()))}
    return model.eval(), info


def _loss(model, a, b):
    za, ra = model(a)
    zb, rb = model(b)
    mse = torch.nn.functional.mse_loss
    return (mse(ra, a) + mse(rb, b) + 0.3 * mse(za, zb) + 0.3 * mse(za, torch.zeros_like(za))
            + 0.3 * mse(zb, torch.zeros_like(zb)))
