"""The certificate: what crosses from the offline computation to the online filter.

A directory holding ``manifest.json`` (the problem, the method, the threshold,
provenance, and a SHA-256 of every file and of the manifest itself),
``value.safetensors`` (the value function) and, for a learned estimator
(Ham-NN), its networks (``h_net.safetensors``, ``u_net.safetensors``). Nothing
is pickled.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from safetensors import safe_open

from reach.deepreach import NeuralValue
from reach.grid import GridValue
from reach.hamiltonian.neural import NeuralHamiltonian
from reach.verify import Verification
from safe_gym import certificate_files as files_
from safe_gym.binding import Binding
from safe_gym.blackbox import GetState, SetState
from safe_gym.estimators import METHODS
from safe_gym.validate import integer
from safe_gym.validate import jsonable as _jsonable  # noqa: F401 (the older import path)

__all__ = ["Certificate"]

VALUE_FILE = "value.safetensors"
VALUE_KINDS = {"GridValue": GridValue, "NeuralValue": NeuralValue}
POLICY_OPTIONS = {"seed", "n_controls", "nodes"}  # make_estimator's keywords


class Certificate:
    """A value function, its safe policy and a threshold, for one env's problem.

    value:      a ``reach.value.ValueFunction``: a ``GridValue`` from the grid solver or a
                ``NeuralValue`` from DeepReach (which reads l(x) from the bound problem).
    method:     the Hamiltonian estimator the policy maximises (``safe_gym.estimators``).
    problem:    the plain data of the env's problem (state box, control box,
                periodic dims, horizon); checked against any env it is bound to.
    threshold:  the filter's default threshold: the verified delta when verified, else 0.
    provenance: env id and parameters, solver settings, version, seed, creation time.
    learned:    the trained estimator (a ``NeuralHamiltonian``) for learned methods;
                saved with the certificate. Other methods are rebuilt from the env.

    policy:     None (the safe policy is the argmax of ``method``'s estimator), or
                {"method": ..., "options": {...}}: another black-box estimator's argmax
                over the same value (``with_policy``).

    ``bind(env)`` (done by ``load(path, env=...)`` and by the filter) attaches the
    env's black box, which the safe policy queries; binding again to another
    env of the same problem moves it there.
    """

    def __init__(self, value, method: str, problem: dict, threshold: float = 0.0, epsilon: float | None = None,
                 beta: float | None = None, provenance: dict | None = None, method_options: dict | None = None,
                 learned: NeuralHamiltonian | None = None, policy: dict | None = None):
        self.value_function = value
        self.policy_spec = None if policy is None else {"method": policy["method"],
                                                        "options": dict(policy.get("options", {}))}
        self.method, self.method_options = method, dict(method_options or {})
        self.problem_data = dict(problem)
        self.threshold, self.epsilon, self.beta = float(threshold), epsilon, beta
        self.provenance = dict(provenance or {})
        self.learned = learned
        self.binding: Binding | None = None  # what ties it to an env (bind)
        self._recent = {}  # state bytes -> value_at, the last few (see value_at)

    # -- binding to an env -----------------------------------------------------------

    def bind(self, env: gym.Env, set_state: SetState | None = None, get_state: GetState | None = None,
             **problem_overrides) -> Certificate:
        """Attach env's black box for the safe policy (a ``safe_gym.binding.Binding``); raises
        ValueError if env's problem differs. Returns this certificate."""
        self.binding = Binding(self, env, set_state, get_state, **problem_overrides)
        self._recent = {}
        return self

    def is_bound_to(self, env: gym.Env) -> bool:
        return self.binding is not None and self.binding.unwrapped is env.unwrapped

    @property
    def problem(self):
        """The bound env's ``ReachProblem`` (with its failure margin l); None until bound."""
        return None if self.binding is None else self.binding.problem

    @property
    def policy(self):
        """The safe policy on the bound env's black box (``reach.policy.ValueGradientPolicy``); None until bound."""
        return None if self.binding is None else self.binding.policy

    def with_policy(self, method: str, **options) -> Certificate:
        """This value function with another safe policy: the argmax of the black-box
        estimator ``method`` (``safe_gym.estimators.METHODS``; e.g. ``"grid"``,
        ``nodes=15``: the grid a Ham-NN classifier u_psi picks from, searched by
        querying the black box at every node) in place of its own estimator's.

        A verification holds for one closed loop, so the copy is unverified
        (threshold 0, no epsilon): verify it before filtering with it. Bound to the
        env this one is bound to; saved and loaded with its policy."""
        if method not in METHODS or method in ("ham-nn", "mb"):
            usable = ", ".join(m for m in METHODS if m not in ("ham-nn", "mb"))
            raise ValueError(f"a policy comes from a black-box estimator ({usable}), got {method!r}")
        unknown = sorted(set(options) - POLICY_OPTIONS)
        if unknown:
            raise ValueError(f"unknown policy options {unknown}; available: {sorted(POLICY_OPTIONS)}")
        provenance = {k: v for k, v in self.provenance.items() if k != "verification"}  # not this policy's
        options = {k: v.item() if isinstance(v, np.generic) else v for k, v in options.items()}  # JSON-able
        cert = Certificate(self.value_function, self.method, self.problem_data, provenance=provenance,
                           method_options=self.method_options, learned=self.learned,
                           policy={"method": method, "options": options})
        if self.binding is not None:
            cert.binding = self.binding.rebind(cert)
        return cert

    def copy(self, env: gym.Env | None = None) -> Certificate:
        """A copy with the same value, policy, threshold and provenance (its own dicts), bound as
        this one is, or to ``env`` where given. The value function and learned networks are
        shared: nothing changes them."""
        cert = Certificate(self.value_function, self.method, self.problem_data, self.threshold, self.epsilon,
                           self.beta, copy.deepcopy(self.provenance), self.method_options, self.learned,
                           self.policy_spec)
        if env is not None and not self.is_bound_to(env):
            cert.bind(env)
        elif self.binding is not None:
            cert.binding = self.binding.rebind(cert)
        return cert

    def _verified(self, threshold, epsilon, beta, record) -> None:
        """Set the verification's outcome (``safe_gym.verify`` does, on its own copy)."""
        self.threshold, self.epsilon, self.beta = float(threshold), epsilon, beta
        self.provenance.pop("verification", None)
        if record is not None:
            self.provenance["verification"] = copy.deepcopy(record)

    @property
    def verification(self) -> list:
        """The results of the verification behind the threshold (``reach.verify.Verification``
        per epsilon), as the provenance records them; [] for an unverified certificate."""
        record = self.provenance.get("verification") or {}
        names = {f.name for f in dataclasses.fields(Verification)}
        return [Verification(**{k: v for k, v in r.items() if k in names}) for r in record.get("results", [])]

    # -- use ---------------------------------------------------------------------------

    def value(self, x) -> torch.Tensor:
        """V(x) at the full horizon: x [B, n] or [n] -> [B].

        Once bound to an env, min(V, l): the exact value never exceeds the failure
        margin l, but a grid's interpolation of a convex l between its nodes can,
        which would call states just inside the failure set safe."""
        x = _batch(x)
        v = self.value_function.value(x)
        if self.problem is None:
            return v
        return torch.minimum(v, self.problem.margin(x.to(v.dtype)).to(v.dtype))

    def contains(self, x) -> torch.Tensor:
        """x [B, n] or [n] -> [B] bool: inside the certified box."""
        return self.value_function.contains(_batch(x))

    def safe_action(self, x) -> torch.Tensor:
        """The safe policy: x [B, n] or [n] -> [B, m]. Needs ``bind(env)``."""
        if self.policy is None:
            raise RuntimeError("the certificate is not bound to an env: call cert.bind(env) first")
        return self.policy(_batch(x))

    def value_at(self, state) -> float:
        """V at one state, n floats (fast path for per-step filtering); min(V, l) once bound.

        The last few answers are kept by the state's bytes: a filter asks V of the state it
        predicted one period ahead, then of the same state read back from a deterministic env,
        and an observation wrapper asks again."""
        state = self._one(state)
        key = state.tobytes()
        if key in self._recent:
            return self._recent[key]
        fast = getattr(self.value_function, "value_one", None)
        if fast is None:
            v = float(self.value(torch.as_tensor(state))[0])
        else:
            v = fast(state)
            if self.binding is not None:
                v = self.binding.capped(v, state)
        if len(self._recent) >= 8:
            del self._recent[next(iter(self._recent))]
        self._recent[key] = v
        return v

    def values_at(self, states) -> np.ndarray:
        """V at a small batch of states [B, n] (numpy) -> [B] float64; min(V, l) once bound.
        The filter's candidate states: one numpy pass for a grid value."""
        states = self._many(states)
        fast = getattr(self.value_function, "value_many", None)
        v = fast(states) if fast is not None else self.value(torch.as_tensor(states)).double().numpy()
        return v if self.binding is None else np.minimum(v, self.binding.margins(states))

    def contains_many(self, states) -> np.ndarray:
        """[B, n] states -> [B] bool: inside the certified box (periodic dimensions always are)."""
        states = self._many(states)
        low, high = np.array(self.problem_data["state_low"]), np.array(self.problem_data["state_high"])
        inside = (states >= low) & (states <= high)
        inside[:, list(self.problem_data["periodic_dims"])] = True
        return inside.all(axis=1)

    def safe_states(self, n: int, seed: int = 0, margin: float = 0.0) -> np.ndarray:
        """n states drawn uniformly in the certificate's box with V >= threshold + margin, [n, d]
        float64: starts the filter calls safe (to evaluate or train from). Raises if 100 n
        draws hold fewer."""
        n = integer("n (states)", n, low=1)
        rng = np.random.default_rng(seed)
        low, high = np.array(self.problem_data["state_low"]), np.array(self.problem_data["state_high"])
        bar, found = self.threshold + float(margin), []
        for _ in range(100):
            x = rng.uniform(low, high, size=(max(n, 256), len(low)))
            found.extend(x[self.values_at(x) >= bar])
            if len(found) >= n:
                return np.array(found[:n])
        raise RuntimeError(f"fewer than {n} of {100 * max(n, 256)} states drawn in the box have V >= {bar:g}")

    def contains_at(self, state) -> bool:
        """One state (n floats) inside the certified box."""
        state = self._one(state)
        grid = getattr(self.value_function, "grid", None)
        return grid.contains_one(state) if grid is not None else bool(self.contains(state)[0])

    def clip_to_box(self, state) -> np.ndarray:
        """The nearest state of the certified box to one state: each dimension clamped to
        [low, high], a periodic one wrapped into it instead."""
        state = self._one(state)
        low, high = np.array(self.problem_data["state_low"]), np.array(self.problem_data["state_high"])
        out = np.clip(state, low, high)
        for d in self.problem_data["periodic_dims"]:
            out[d] = low[d] + (state[d] - low[d]) % (high[d] - low[d])
        return out

    @property
    def candidate_controls(self) -> np.ndarray | None:
        """[K, m] float64: the fixed controls the safe policy chooses among (Ham-CA: the
        control box's corners), or None when its estimator has no fixed set or it is unbound."""
        return None if self.binding is None else self.binding.candidates

    def safe_action_at(self, state) -> np.ndarray:
        """The safe action at one state, [m] numpy."""
        if self.policy is None:
            raise RuntimeError("the certificate is not bound to an env: call cert.bind(env) first")
        return self.binding.safe_action_at(self.value_function, self._one(state))

    def _one(self, state) -> np.ndarray:
        """One state as float64 [n]; a wrong length or a NaN raises (the fast paths trust it)."""
        s = np.asarray(state, dtype=np.float64)
        n = len(self.problem_data["state_low"])
        # A sum of Python floats is NaN or inf if any entry is: 0.4 us against numpy's 3.
        if s.shape != (n,) or not math.isfinite(sum(s.tolist())):
            raise ValueError(f"a state must be {n} finite numbers, got {np.asarray(state).tolist()!r}")
        return s

    def _many(self, states) -> np.ndarray:
        """States as float64 [B, n]; a wrong shape or a NaN raises."""
        s = np.asarray(states, dtype=np.float64)
        n = len(self.problem_data["state_low"])
        if s.ndim != 2 or s.shape[1] != n or not np.isfinite(s).all():
            raise ValueError(f"states must be [B, {n}] finite numbers, got shape {s.shape}")
        return s

    def policy_digest(self) -> str:
        """SHA-256 of what the safe policy is made of: the value function's and the learned
        estimator's files, the method, its options and the problem; not the threshold nor
        the provenance (a verification changes those, not the policy)."""
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            self.value_function.save(tmp / VALUE_FILE)
            files = [VALUE_FILE] + (self.learned.save(tmp) if self.learned is not None else [])
            body = {"files": {name: _content_sha256(tmp / name) for name in files}, "method": self.method,
                    "method_options": self.method_options, "policy": self.policy_spec, "problem": self.problem_data}
        return hashlib.sha256(json.dumps(body, sort_keys=True, default=repr).encode()).hexdigest()

    # -- files -------------------------------------------------------------------------

    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write the certificate folder at ``path`` and return it.

        An existing path is refused unless it is a certificate and ``overwrite`` is set; a folder
        that is not a certificate (or holds other files) is never touched. The replacement is
        crash-safe: a kill at any moment leaves the old or the new certificate loadable at ``path``
        (``safe_gym.certificate_files``)."""
        def fill(folder: Path) -> dict:
            self.value_function.save(folder / VALUE_FILE)
            files = [VALUE_FILE] + (self.learned.save(folder) if self.learned is not None else [])
            manifest = {
                "format": files_.FORMAT, "value_kind": type(self.value_function).__name__, "method": self.method,
                "method_options": self.method_options, "problem": self.problem_data, "threshold": self.threshold,
                "epsilon": self.epsilon, "beta": self.beta, "provenance": self.provenance,
                "files": {name: files_.sha256(folder / name) for name in files}, "learned": self.learned is not None,
            }
            if self.policy_spec is not None:  # only when set: older manifests keep their hashes
                manifest["policy"] = self.policy_spec
            return manifest

        return files_.write(path, fill, overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike, env: gym.Env | None = None, **bind_options) -> Certificate:
        """Read and check a certificate folder (its hashes, and its contents as data); with
        ``env``, also bind (and check) it. A save interrupted mid-swap is recovered first."""
        path = files_.locate(path)
        manifest = files_.read_manifest(path)
        kind = VALUE_KINDS.get(manifest["value_kind"])
        if kind is None:
            raise ValueError(f"{path}: value kind {manifest['value_kind']!r} is not supported by this version")
        learned = NeuralHamiltonian.load(path) if manifest.get("learned") else None
        cert = cls(kind.load(path / VALUE_FILE), manifest["method"], manifest["problem"],
                   manifest["threshold"], manifest["epsilon"], manifest["beta"], manifest["provenance"],
                   manifest["method_options"], learned, manifest.get("policy"))
        return cert.bind(env, **bind_options) if env is not None else cert

    def __repr__(self) -> str:
        policy = "" if self.policy_spec is None else f", policy={self.policy_spec['method']!r}"
        return (f"Certificate(method={self.method!r}{policy}, env={self.provenance.get('env_id')!r}, "
                f"threshold={self.threshold}, bound={self.policy is not None})")


def _batch(x) -> torch.Tensor:
    x = torch.as_tensor(np.asarray(x, dtype=np.float64) if not isinstance(x, torch.Tensor) else x)
    return x[None] if x.ndim == 1 else x


def _content_sha256(path: Path) -> str:
    """SHA-256 of a safetensors file's tensors and metadata, not of its bytes: the header's
    metadata is written in no fixed order, so two saves of one value differ byte for byte."""
    h = hashlib.sha256()
    with safe_open(str(path), framework="pt") as f:
        h.update(json.dumps(f.metadata() or {}, sort_keys=True).encode())
        for name in sorted(f.keys()):
            t = f.get_tensor(name).contiguous()
            h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()
