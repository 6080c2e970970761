"""Where embarrassingly parallel shards run: in this process, in processes of this machine, or as Ray tasks.

A shard is ``fn(*args)`` for a module-level ``fn``; its result depends on its arguments
alone, so the same shards give the same results, bit for bit, wherever they run and in
whatever order they finish. Callers cut their work into shards of a fixed size (never by
the number of workers) and put the results back in shard order.

``Processes(workers=2)`` runs the shards in that many processes of this machine, torch on one
thread in each (a shard's batches are too small for two threads to share well). They are
forked on Linux, so a script without an ``if __name__ == "__main__"`` guard works, and
spawned elsewhere.

``Ray(workers=2)`` runs each shard as a Ray task of one CPU. It starts a local Ray of
``workers`` CPUs when none is running (``address=`` joins a running cluster instead:
``Ray(address="auto")`` or ``"ray://host:10001"``) and leaves one the caller started as
it is. A worker that dies mid-shard has its shard rerun (``max_retries`` times), so
nothing is lost or counted twice; callers that checkpoint keep each finished shard as
it arrives, as they do in process.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

__all__ = ["BACKENDS", "Processes", "Ray", "as_executor", "run_shards"]

BACKENDS = ("local", "processes", "ray")


@dataclass(frozen=True)
class Processes:
    """Run shards in ``workers`` processes of this machine, torch on one thread in each (so a
    forked child never enters the parent's thread pool). ``shared`` is pickled once per worker."""

    workers: int = 2

    def __post_init__(self):
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be a positive integer, got {self.workers!r}")

    def run(self, fn: Callable, shards: list[tuple], shared: tuple = ()) -> Iterator[tuple[int, object]]:
        """Yield (shard index, fn(*shared, *shard)) as shards finish."""
        import pickle
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from multiprocessing import get_context

        workers = min(self.workers, len(shards))
        if workers <= 1:  # one shard: a process to start would cost more than it saves
            yield from run_shards(None, fn, shards, shared)
            return
        context = get_context("fork" if sys.platform == "linux" else "spawn")
        pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_keep_shared,
                                   initargs=(pickle.dumps((fn, shared)),))
        try:
            futures = {pool.submit(_shared_call, *shard): i for i, shard in enumerate(shards)}
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:  # stopped early or failed: the rest is not wanted
            pool.shutdown(cancel_futures=True)


_SHARED: tuple | None = None  # (fn, shared arguments) in a Processes worker


def _keep_shared(payload: bytes) -> None:
    global _SHARED
    import pickle

    import torch

    torch.set_num_threads(1)
    _SHARED = pickle.loads(payload)


def _shared_call(*shard):
    fn, shared = _SHARED
    return fn(*shared, *shard)


@dataclass(frozen=True)
class Ray:
    """Run shards as Ray tasks. workers: how many run at once (and the CPUs of the local Ray
    this starts when none is running); None: as many as the cluster takes. address: a running
    cluster to join instead; max_retries: reruns of a shard whose worker died."""

    workers: int | None = 2
    address: str | None = None
    max_retries: int = 3

    def __post_init__(self):
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int)
                                         or self.workers < 1):
            raise ValueError(f"workers must be a positive integer or None, got {self.workers!r}")
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise ValueError(f"max_retries must be a non-negative integer, got {self.max_retries!r}")

    def start(self):
        """The ``ray`` module, initialised: joined to ``address``, or a local Ray of ``workers``
        CPUs, or the one already running."""
        try:
            import ray
        except ImportError:
            raise ImportError("backend='ray' needs Ray: pip install 'safe-gym-reach[ray]'") from None
        if not ray.is_initialized():
            if self.address is not None:
                ray.init(address=self.address, log_to_driver=False)
            else:
                ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False,
                         configure_logging=False)
        return ray

    def run(self, fn: Callable, shards: list[tuple], shared: tuple = ()) -> Iterator[tuple[int, object]]:
        """Yield (shard index, fn(*shared, *shard)) as shards finish. ``shared``: arguments
        every shard takes, put in Ray's object store once."""
        ray = self.start()
        refs = [ray.put(a) for a in shared]
        task = ray.remote(num_cpus=1, max_retries=self.max_retries)(_one_thread_call)
        waiting, pending = list(enumerate(shards))[::-1], {}
        at_once = self.workers or len(shards)
        try:
            while waiting or pending:
                while waiting and len(pending) < at_once:  # at most `workers` shards in flight
                    i, shard = waiting.pop()
                    pending[task.remote(fn, *refs, *shard)] = i
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    yield pending.pop(ref), ray.get(ref)
        finally:
            for ref in pending:  # stopped early: the rest is not wanted
                ray.cancel(ref, force=True)


def _one_thread_call(fn, *args):
    """A shard in a worker of one CPU: torch on one thread, as the task's resources say."""
    import torch

    torch.set_num_threads(1)
    return fn(*args)


def as_executor(backend) -> Processes | Ray | None:
    """None (this process) for "local", ``Processes()`` for "processes" (2 workers), a ``Ray``
    for "ray" (2 workers), or the Processes or Ray given."""
    if isinstance(backend, (Processes, Ray)):
        return backend
    if backend == "local" or backend is None:
        return None
    if backend == "processes":
        return Processes()
    if backend == "ray":
        return Ray()
    raise ValueError(f"backend must be one of {BACKENDS}, a reach.parallel.Processes(...) or a "
                     f"reach.parallel.Ray(...), got {backend!r}")


def run_shards(executor: Processes | Ray | None, fn: Callable, shards: Iterable[tuple],
               shared: tuple = ()) -> Iterator[tuple[int, object]]:
    """(index, fn(*shared, *shard)) for each shard: in order here, as finished elsewhere."""
    shards = list(shards)
    if executor is None:
        for i, shard in enumerate(shards):
            yield i, fn(*shared, *shard)
    else:
        yield from executor.run(fn, shards, shared)
