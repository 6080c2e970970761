"""(envs never imports reach: this is reach._files's rule, for the envs' own files.)

Files written whole or not at all: a temporary file of a unique name beside the target,
renamed over it. A crash leaves the old file or the new one, never half of one, and never
touches a file of the user's that happens to be named like a fixed temporary name."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def replace_atomically(path, write: Callable[[Path], object]) -> Path:
    """``write(tmp)`` into a fresh temporary file beside ``path``, then rename it to ``path``;
    the temporary file is removed if ``write`` fails. The file gets the mode the umask gives."""
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp's 0600 would differ from the user's other files
        with open(tmp, "rb") as handle:  # on disk before the rename makes it the file
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return path
