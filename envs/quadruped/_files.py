"""The shipped files' format: safetensors arrays with a JSON header, written atomically."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors import SafetensorError, safe_open
from safetensors.numpy import load_file, save_file

from envs._files import replace_atomically


def save_arrays(path, arrays: dict, meta: dict) -> None:
    """numpy arrays and a JSON-able header, via a temporary file renamed into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    replace_atomically(path, lambda tmp: save_file(arrays, str(tmp), metadata={"meta": json.dumps(meta)}))


def load_arrays(path, what: str, needed: tuple[str, ...]) -> tuple[dict, dict]:
    """(arrays, header) of a file ``save_arrays`` wrote; a ValueError naming the file
    if it is not one, or lacks the ``needed`` arrays."""
    path = Path(path)
    try:
        with safe_open(str(path), "np") as f:
            meta = json.loads((f.metadata() or {})["meta"])
        arrays = load_file(str(path))
    except (SafetensorError, KeyError, json.JSONDecodeError, OSError) as e:
        raise ValueError(f"{path} is not a saved {what} ({e})") from None
    missing = [k for k in needed if k not in arrays]
    if missing or not isinstance(meta, dict):
        raise ValueError(f"{path} is not a saved {what} (missing {missing or 'its header'})")
    return arrays, meta
