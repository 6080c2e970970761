"""Files written whole or not at all: a temporary file of a unique name beside the target,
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


def check_file_target(path, what: str) -> Path:
    """Raise ValueError unless ``path`` can be a file: not a folder, and no file where a folder
    of its path should be (said before the work whose result it keeps, not after)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder: give a file name")
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"{what} {path} cannot be written: {ancestor} is a file")
    return path


def checkpoint_metadata(path, what: str) -> dict:
    """The header of the safetensors checkpoint ``path``; a file of another kind (perhaps the
    user's) is a ValueError, so that it is never overwritten."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except Exception as e:  # noqa: BLE001 - whatever the reader raises: not a safetensors file
        raise ValueError(f"checkpoint {path} exists and is not a {what} ({e}); nothing of yours is overwritten: "
                         "pass another path, or delete it") from None
