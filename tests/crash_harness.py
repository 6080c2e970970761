"""Kill a certificate save at each of its filesystem steps.

A step is a call of one of ``STEPS`` (renames, removals, mode changes, fsyncs, folder
creation, the value file's and the manifest's writes, and whatever they call of each other)
made while the save runs. ``steps_of`` records them; ``killed_at(save, k)`` forks a child that
runs the save and SIGKILLs itself just before its k-th step, as an OOM kill or a kill -9
would stop it. Used by tests/test_certificate_files.py and bench/reliability.py.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import signal
import tempfile
from collections.abc import Callable
from contextlib import contextmanager

import reach.grid.value as grid_value

STEPS = [(os, "rename"), (os, "replace"), (os, "rmdir"), (os, "mkdir"), (os, "chmod"), (os, "fsync"),
         (shutil, "rmtree"), (tempfile, "mkdtemp"), (pathlib.Path, "write_text"), (grid_value, "save_file")]


@contextmanager
def counting(on_step: Callable[[str], None]):
    """Call ``on_step(name)`` before every call of a step function inside the block."""
    originals = [(owner, name, getattr(owner, name)) for owner, name in STEPS]

    def wrap(fn, name):
        def step(*args, **kwargs):
            on_step(name)
            return fn(*args, **kwargs)
        return step

    for owner, name, fn in originals:
        setattr(owner, name, wrap(fn, name))
    try:
        yield
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)


def steps_of(save: Callable[[], object]) -> list[str]:
    """The names of the steps ``save()`` takes, in order (it runs once, to completion)."""
    names: list[str] = []
    with counting(names.append):
        save()
    return names


def killed_at(save: Callable[[], object], k: int) -> bool:
    """Run ``save()`` in a forked child killed just before its k-th step (0-based); True if the
    kill happened (False: the save finished in fewer steps)."""
    pid = os.fork()
    if pid == 0:  # the child: never returns into the test runner
        taken = 0

        def step(_name):
            nonlocal taken
            if taken == k:
                os.kill(os.getpid(), signal.SIGKILL)
            taken += 1

        try:
            with counting(step):
                save()
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
