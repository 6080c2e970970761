"""Algorithm 1: Hamiltonian labels from black-box queries, sharded and resumable.

Each sample is a state x (uniform in the state box, or given), a unit costate
p^ (uniform in [-1, 1]^n, normalised; or a given gradient, normalised, with its
norm kept), and M controls drawn uniformly from the control box. Every
(x, u_k) pair is one black-box query; the labels are

    H_bar = max_k <p^, f^(x, u_k)>,   u* = the maximising u_k.

``refine_steps`` > 0 then polishes u* by a projected pattern search (each
coordinate moved by +-step, clipped to the box, the best move kept, the step
halved in rounds where no move helps; 2m queries per round): it can only raise H_bar towards the true maximum, and
for a control-affine system it lands on the maximising vertex that M random
draws approach only to O(1/sqrt(M)). With ``refine_steps=0`` the labels are
Algorithm 1's exactly.

Samples are written in chunks (``chunk_00000.safetensors``, ...), each written
atomically (a temporary file, then a rename) and seeded by (seed, chunk index)
alone, so an interrupted collection resumes where it stopped and gives the same
dataset as an uninterrupted one.

``face_fraction`` > 0 moves that share of the uniform states towards the box's
faces: in each such state every non-periodic coordinate, with probability 1/2,
is redrawn within ``face_depth`` (a fraction of the box's width) of its lower or
upper bound. Uniform draws leave the faces, edges and corners of the box
thinly covered (half the density of the interior at a face, a quarter at an
edge), and a grid solve reads H there as much as anywhere: the network's
errors concentrate where its data thins out.
"""

from __future__ import annotations

import concurrent.futures as futures
import dataclasses
import hashlib
import json
import multiprocessing
import time
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from reach._checks import as_batch
from reach._digest import tensor_digest
from reach._files import replace_atomically
from reach.blackbox import BlackBox
from reach.hamiltonian.sampled import ProjectedFlowMax
from reach.parallel import Processes, Ray
from reach.problem import ReachProblem

__all__ = ["CollectSettings", "Dataset", "collect", "label_transitions", "toward_faces"]

FORMAT = "safe-gym/hamiltonian-dataset/1"
FACE_DEPTH = 0.05
FIELDS = ("x", "p", "p_norm", "h", "u", "flow_abs_max")


@dataclasses.dataclass
class Dataset:
    """Samples of Algorithm 1, as float64 tensors.

    x [N, n] states, p [N, n] unit costates, p_norm [N] the norm of the costate
    each p was normalised from (1 for drawn ones), h [N] labels H_bar at p,
    u [N, m] maximising controls, flow_abs_max [N, n] the largest |f^_i| over
    the sample's controls. ``settings`` says how it was collected; ``info``
    how long it took.
    """

    x: torch.Tensor
    p: torch.Tensor
    p_norm: torch.Tensor
    h: torch.Tensor
    u: torch.Tensor
    flow_abs_max: torch.Tensor
    settings: dict
    info: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return self.x.shape[0]

    @classmethod
    def load(cls, path) -> Dataset:
        """Every chunk of a collection directory, in order; raises if one is missing."""
        path = Path(path)
        manifest = _read_manifest(path)
        if manifest is None:
            raise ValueError(f"{path} is not a dataset directory (no manifest.json)")
        n_chunks = manifest["n_chunks"]
        missing = [i for i in range(n_chunks) if not _chunk_done(path, i, manifest["fingerprint"])]
        if missing:
            raise ValueError(f"{path}: chunks {missing[:5]}{'...' if len(missing) > 5 else ''} are missing or "
                             f"incomplete; run collect() again with the same arguments to finish it")
        parts = [load_file(str(_chunk_path(path, i))) for i in range(n_chunks)]
        data = {k: torch.cat([p[k] for p in parts]) for k in FIELDS}
        return cls(**data, settings=manifest["settings"], info=manifest.get("info", {}))

    def merged(self, other: Dataset) -> Dataset:
        """This dataset followed by ``other`` (an augmentation round, say)."""
        data = {k: torch.cat([getattr(self, k), getattr(other, k)]) for k in FIELDS}
        return Dataset(**data, settings={"parts": [self.settings, other.settings]})


@dataclasses.dataclass(frozen=True)
class CollectSettings:
    """What Algorithm 1 labels: ``n_states`` states (uniform in the box, or given to
    ``collect``) times ``n_controls`` sampled controls each, from ``seed``, written in chunks of
    ``chunk_states``; refine_steps, face_fraction, face_depth: see the module's note (the face
    share applies to drawn states only). A collection's folder is tied to these settings."""

    n_states: int
    n_controls: int
    seed: int = 0
    chunk_states: int = 10_000
    refine_steps: int = 8
    face_fraction: float = 0.0
    face_depth: float = FACE_DEPTH


def collect(blackbox: BlackBox, problem: ReachProblem, settings: CollectSettings, *, out_dir,
            states: torch.Tensor | None = None, gradients: torch.Tensor | None = None, backend="local",
            compile: bool = False, progress: bool = True) -> Dataset:
    """Run Algorithm 1 (``settings``) into ``out_dir`` (resuming what is there) and return the dataset.

    states:     optional [n_states, n] states to label instead of uniform draws.
    gradients:  optional [n_states, n] costates (value gradients, say) instead of
                uniform unit draws; normalised, their norms kept in ``p_norm``.
    backend:    "local" (one process, batched queries; ``compile`` runs them
                through torch.compile), "process" or a ``reach.parallel.Processes(workers=)``
                (2 or ``workers`` processes, one chunk each at a time, for black boxes that
                step one state at a time; the black box must pickle), or "ray" / a
                ``reach.parallel.Ray``: each chunk a Ray task (``workers`` at once).
                Every backend labels the same chunks from the same seeds: the
                dataset is the same bit for bit, and a chunk whose worker died
                is labelled again.
    Raises ValueError if ``out_dir`` holds a collection made with other settings.
    """
    if not isinstance(settings, CollectSettings):
        raise TypeError(f"settings must be a reach.dataset.CollectSettings, got {type(settings).__name__}")
    n_states, n_controls, seed = settings.n_states, settings.n_controls, settings.seed
    chunk_states, refine_steps = settings.chunk_states, settings.refine_steps
    face_fraction, face_depth = settings.face_fraction, settings.face_depth
    n = problem.state_dim
    if n_states < 1 or n_controls < 1 or chunk_states < 1 or refine_steps < 0:
        raise ValueError("n_states, n_controls and chunk_states must be positive and refine_steps >= 0")
    if not (0.0 <= face_fraction <= 1.0 and 0.0 < face_depth <= 0.5):
        raise ValueError(f"face_fraction must be in [0, 1] and face_depth in (0, 0.5], got {face_fraction}, "
                         f"{face_depth}")
    if not isinstance(backend, (Ray, Processes)) and backend not in ("local", "process", "ray"):
        raise ValueError("backend must be 'local', 'process', 'ray', a reach.parallel.Processes or a "
                         f"reach.parallel.Ray, got {backend!r}")
    for name, given in (("states", states), ("gradients", gradients)):
        if given is not None and tuple(as_batch(name, given, n).shape) != (n_states, n):
            raise ValueError(f"{name} must have shape [{n_states}, {n}], got {tuple(given.shape)}")
    if gradients is not None and bool((torch.linalg.vector_norm(gradients.double(), dim=1) == 0).any()):
        raise ValueError("gradients contain a zero vector, which has no direction to label")
    recorded = {"n_states": n_states, "n_controls": n_controls, "seed": seed, "chunk_states": chunk_states,
                "refine_steps": refine_steps, "face_fraction": face_fraction, "face_depth": face_depth,
                "state_box": [list(problem.state_box.low), list(problem.state_box.high)],
                "control_box": [list(problem.control_box.low), list(problem.control_box.high)],
                "periodic_dims": list(problem.periodic_dims), "dt": getattr(blackbox, "dt", None),
                "states": tensor_digest(states), "gradients": tensor_digest(gradients)}
    fingerprint = hashlib.sha256(json.dumps(recorded, sort_keys=True).encode()).hexdigest()
    out = Path(out_dir)
    n_chunks = -(-n_states // chunk_states)
    manifest = _start(out, recorded, fingerprint, n_chunks)
    todo = [i for i in range(n_chunks) if not _chunk_done(out, i, fingerprint)]
    job = _Job(out, blackbox, _portable(problem), recorded, fingerprint, compile and backend == "local")

    def inputs(i):
        sl = slice(i * chunk_states, min(n_states, (i + 1) * chunk_states))
        part = [None if t is None else t[sl].double() for t in (states, gradients)]
        return i, *part, sl.stop - sl.start

    # seconds_total: the labelling's clock over every run, written after each chunk, so that a
    # collection cut short and resumed still counts what its first part cost
    before = manifest.get("info", {})
    base = before.get("seconds_total", before.get("seconds_last_run", 0.0))
    started, done_queries, chunks = time.perf_counter(), 0, 0
    bar = tqdm(total=n_states, initial=n_states - sum(inputs(i)[3] for i in todo),
               disable=not progress, unit="state", desc="Algorithm 1")
    for _, rows in _run(job, [inputs(i) for i in todo], backend):
        done_queries += rows * (n_controls + 2 * problem.control_dim * refine_steps)
        chunks += 1
        seconds = time.perf_counter() - started
        manifest["info"] = {"seconds_last_run": seconds, "queries_last_run": done_queries,
                            "queries_per_second": done_queries / seconds if seconds > 0 else None,
                            "chunks_last_run": chunks, "seconds_total": base + seconds}
        _write_json(out / "manifest.json", manifest)
        bar.update(rows)
        bar.set_postfix_str(f"{done_queries / seconds:.3g} queries/s")
    bar.close()
    return Dataset.load(out)


@dataclasses.dataclass
class _Job:
    out: Path
    blackbox: BlackBox
    problem: ReachProblem
    settings: dict
    fingerprint: str
    compile: bool
    _kernel: ProjectedFlowMax | None = None

    def label_chunk(self, i: int, states, gradients, rows: int) -> int:
        self.save_chunk(i, self.samples(i, states, gradients, rows))
        return rows

    def save_chunk(self, i: int, tensors: dict) -> None:
        meta = {"fingerprint": self.fingerprint, "index": str(i)}
        replace_atomically(_chunk_path(self.out, i), lambda tmp: save_file(tensors, str(tmp), metadata=meta))

    def samples(self, i: int, states, gradients, rows: int) -> dict:
        """Chunk i's samples; its random numbers come from (seed, i) alone."""
        s, problem = self.settings, self.problem
        gen = torch.Generator().manual_seed(int(np.random.SeedSequence([s["seed"], i]).generate_state(1)[0]))
        n, m = problem.state_dim, problem.control_dim
        if states is None:
            x = problem.state_box.sample(rows, generator=gen, dtype=torch.float64)
            if s["face_fraction"] > 0:
                x = toward_faces(x, problem, s["face_fraction"], s["face_depth"], gen)
        else:
            x = states
        g = (2 * torch.rand(rows, n, generator=gen, dtype=torch.float64) - 1) if gradients is None else gradients
        norm = torch.linalg.vector_norm(g, dim=1)
        p = g / norm[:, None]
        if gradients is None:
            norm = torch.ones(rows, dtype=torch.float64)
        kernel = self.kernel()
        h = torch.empty(rows, dtype=torch.float64)
        u = torch.empty(rows, m, dtype=torch.float64)
        amax = torch.empty(rows, n, dtype=torch.float64)
        k = s["n_controls"]
        per = max(1, 2 ** 22 // (k * m))  # states per batch of drawn controls (~32 MB of controls)
        for a in range(0, rows, per):
            b = min(rows, a + per)
            controls = _draw_controls(problem, b - a, k, gen)
            h[a:b], idx, amax[a:b] = kernel(x[a:b], p[a:b], controls, abs_max=True)
            u[a:b] = controls[torch.arange(b - a), idx]
        h, u = self.refine(kernel, x, p, h, u)
        return {"x": x.contiguous(), "p": p.contiguous(), "p_norm": norm.contiguous(), "h": h, "u": u,
                "flow_abs_max": amax}

    def refine(self, kernel, x, p, h, u):
        """Projected pattern search from the best drawn control (see the module's note)."""
        lo, hi = self.problem.control_box.tensors(dtype=torch.float64)
        m = u.shape[1]
        step = ((hi - lo) / 4).expand(len(u), m)
        moves = torch.cat([torch.eye(m, dtype=torch.float64), -torch.eye(m, dtype=torch.float64)])  # [2m, m]
        for _ in range(self.settings["refine_steps"]):
            trial = torch.minimum(torch.maximum(u[:, None, :] + moves * step[:, None, :], lo), hi)  # [B, 2m, m]
            h_trial, idx, _ = kernel(x, p, trial)
            better = h_trial > h
            u = torch.where(better[:, None], trial[torch.arange(len(u)), idx], u)
            h = torch.where(better, h_trial, h)
            step = torch.where(better[:, None], step, step / 2)  # shrink only where no move helped
        return h, u

    def kernel(self) -> ProjectedFlowMax:
        if self._kernel is None:
            self._kernel = ProjectedFlowMax(self.blackbox, self.problem, compile=self.compile)
        return self._kernel


def label_transitions(x: torch.Tensor, flows: torch.Tensor, controls: torch.Tensor, costates: int = 1,
                      seed: int = 0) -> Dataset:
    """Algorithm 1's labels for a finite control set whose flows were recorded.

    For simulators whose states cannot be drawn from a box (a walking robot's are
    visited, not chosen), the queries happen while the data is gathered: x [N, n]
    visited states, flows [N, K, n] the flow under each of the K controls
    [K, m]. Each state gets ``costates`` unit costates (uniform in [-1, 1]^n,
    normalised; seeded), each labelled H_bar = max_k <p, f_k> with u* its control.
    """
    x, flows, controls = x.double(), flows.double(), controls.double()
    if x.ndim != 2 or flows.shape != (x.shape[0], controls.shape[0], x.shape[1]) or controls.ndim != 2:
        raise ValueError(f"need x [N, n], flows [N, K, n] and controls [K, m], got {tuple(x.shape)}, "
                         f"{tuple(flows.shape)}, {tuple(controls.shape)}")
    if costates < 1:
        raise ValueError(f"costates must be >= 1, got {costates}")
    if not (bool(torch.isfinite(x).all()) and bool(torch.isfinite(flows).all())):
        raise ValueError("x and flows must be finite")
    gen = torch.Generator().manual_seed(seed)
    x = x.repeat_interleave(costates, 0)
    flows = flows.repeat_interleave(costates, 0)
    g = 2 * torch.rand(x.shape, generator=gen, dtype=torch.float64) - 1
    p = g / torch.linalg.vector_norm(g, dim=1, keepdim=True)
    h, idx = torch.einsum("bkn,bn->bk", flows, p).max(1)
    return Dataset(x=x, p=p, p_norm=torch.ones(len(x), dtype=torch.float64), h=h, u=controls[idx],
                   flow_abs_max=flows.abs().amax(1),
                   settings={"label_transitions": {"states": len(x) // costates, "controls": controls.tolist(),
                                                   "costates": costates, "seed": seed}})


def toward_faces(x: torch.Tensor, problem: ReachProblem, fraction: float, depth: float,
                  gen: torch.Generator) -> torch.Tensor:
    """A ``fraction`` of the rows with each non-periodic coordinate, w.p. 1/2, near a face."""
    lo, hi = problem.state_box.tensors(dtype=torch.float64)
    rows, n = x.shape
    chosen = torch.rand(rows, 1, generator=gen, dtype=torch.float64) < fraction
    moved = chosen & (torch.rand(rows, n, generator=gen, dtype=torch.float64) < 0.5)
    moved[:, list(problem.periodic_dims)] = False
    upper = torch.rand(rows, n, generator=gen, dtype=torch.float64) < 0.5
    offset = torch.rand(rows, n, generator=gen, dtype=torch.float64) * depth * (hi - lo)
    near = torch.where(upper, hi - offset, lo + offset)
    return torch.where(moved, near, x)


def _draw_controls(problem: ReachProblem, rows: int, k: int, gen: torch.Generator) -> torch.Tensor:
    """[rows, k, m] uniform controls, stored control-major: the query kernel reads
    each control coordinate as one contiguous column, so no copy is made there."""
    lo, hi = problem.control_box.tensors(dtype=torch.float64)
    m = len(lo)
    # Drawn in float32 (a third faster, and random draws need no more digits), mapped in float64.
    u = torch.rand(m, rows * k, generator=gen, dtype=torch.float32).to(torch.float64)
    u = lo[:, None] + (hi - lo)[:, None] * u
    return u.reshape(m, rows, k).permute(1, 2, 0)


def _run(job: _Job, tasks: list, backend):
    """Yield (chunk index, rows) as chunks finish (in order for "local")."""
    workers = backend.workers if isinstance(backend, (Ray, Processes)) else 2
    if backend == "local" or not tasks:
        for task in tasks:
            yield task[0], job.label_chunk(*task)
        return
    if backend == "ray" or isinstance(backend, Ray):
        # each chunk a Ray task (the job in the object store once); its samples come back and are
        # written here, so workers on other machines need no share of this folder
        executor = backend if isinstance(backend, Ray) else Ray(workers=workers)
        for i, tensors in executor.run(_chunk_samples, [tuple(t) for t in tasks], (job,)):
            job.save_chunk(tasks[i][0], tensors)
            yield tasks[i][0], tasks[i][3]
        return
    context = multiprocessing.get_context("spawn")  # fork can deadlock once torch has started threads
    with futures.ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_one_thread) as pool:
        pending = {pool.submit(job.label_chunk, *task): task[0] for task in tasks}
        for done in futures.as_completed(pending):
            yield pending[done], done.result()


def _chunk_samples(job: _Job, *task) -> dict:
    return job.samples(*task)


def _one_thread() -> None:
    torch.set_num_threads(1)


def _start(out: Path, settings: dict, fingerprint: str, n_chunks: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    manifest = _read_manifest(out)
    if manifest is not None and manifest["fingerprint"] != fingerprint:
        raise ValueError(f"{out} holds a collection made with other arguments; pass another out_dir "
                         f"or delete it (its settings: {manifest['settings']})")
    if manifest is None:
        manifest = {"format": FORMAT, "fingerprint": fingerprint, "n_chunks": n_chunks, "settings": settings}
        _write_json(out / "manifest.json", manifest)
    return manifest


def _read_manifest(out: Path) -> dict | None:
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except FileNotFoundError:
        return None
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{out}/manifest.json is not a Hamiltonian dataset manifest")
    return manifest


def _chunk_path(out: Path, i: int) -> Path:
    return out / f"chunk_{i:05d}.safetensors"


def _chunk_done(out: Path, i: int, fingerprint: str) -> bool:
    """A chunk counts once its file is complete and from this collection."""
    path = _chunk_path(out, i)
    if not path.exists():
        return False
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception:  # noqa: BLE001 - a damaged file is redone, not trusted
        return False
    return meta.get("fingerprint") == fingerprint and meta.get("index") == str(i)


def _write_json(path: Path, data: dict) -> None:
    replace_atomically(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n"))


def _no_margin(x):
    raise RuntimeError("the dataset's copy of the problem carries no failure margin")


def _portable(problem: ReachProblem) -> ReachProblem:
    """The problem without its failure margin (often a lambda, which cannot pickle);
    labelling never uses it."""
    return dataclasses.replace(problem, failure_margin=_no_margin)
