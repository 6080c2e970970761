"""Checked on ``import safe_gym``, before anything else: the distribution installs three import
packages side by side (safe_gym, reach, envs; docs/layout.md says why). A project of the user's
with a package of the same generic name earlier on sys.path (an ``envs/`` folder beside a
script) would be imported in their place and fail later, obscurely: say so now."""

import importlib.util
from pathlib import Path


def check_siblings() -> None:
    """ImportError unless ``reach`` and ``envs`` resolve to the folders beside ``safe_gym``."""
    home = Path(__file__).resolve().parent.parent
    for name in ("reach", "envs"):
        spec = importlib.util.find_spec(name)
        found = [] if spec is None else [Path(p).resolve() for p in spec.submodule_search_locations or ()]
        if spec is not None and home / name not in found:
            where = spec.origin or ", ".join(map(str, found)) or "?"
            raise ImportError(f"'import {name}' finds {where}, not safe-gym's {home / name}: a package of yours "
                              f"named {name!r} comes first on sys.path; rename it or run from another folder")


check_siblings()
