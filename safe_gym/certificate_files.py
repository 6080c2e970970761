"""Certificate folders on disk: written crash-safely, never over what is not a certificate,
recovered after an interrupted replacement, and read back as checked data.

A save writes a complete new folder beside the target (``.<name>.<random>.safe-gym-new``), then
swaps it in with two renames: the old certificate to ``.<name>.<random>.safe-gym-old``, the new one to the
target. A process killed at any step leaves the target holding the old certificate or the new
one, or (between the two renames) neither but both beside it; ``locate`` finds that case and
renames the newest complete one back into place. The manifest's SHA-256 sums detect damage,
not forgery: anyone who can write the folder can write a matching hash (see docs/certificates.md
for a keyed signature).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors import safe_open

from safe_gym.validate import number

__all__ = ["FORMAT", "MANIFEST", "check_target", "is_certificate", "locate", "read_manifest", "write"]

FORMAT = "safe-gym/certificate/1"
MANIFEST = "manifest.json"
_LEFTOVER = r"\.{name}\.[A-Za-z0-9_]{{8}}\.safe-gym-(new|old|probe)"  # mkdtemp's 8 random characters
CERTIFICATE_FILES = {MANIFEST, "value.safetensors", "h_net.safetensors", "u_net.safetensors"}


def is_certificate(path: Path) -> bool:
    """A folder holding a readable manifest of this format and nothing but the files it names."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
        names = set(manifest["files"]) | {MANIFEST}
        return manifest.get("format") == FORMAT and {p.name for p in path.iterdir()} <= names
    except (OSError, ValueError, KeyError, TypeError):
        return False


def check_target(path, overwrite: bool = False, *, writing: Path | None = None) -> Path:
    """Raise before any work unless a certificate can be written at ``path``: nothing there, or
    (with ``overwrite``) a certificate, inside a folder this process may write."""
    path = Path(path)
    if path.is_symlink():
        raise FileExistsError(f"{path} is a symbolic link: give the folder it points to, or another path")
    if path.is_dir() and not any(path.iterdir()):
        pass  # an empty folder holds nothing to lose: the certificate takes its place
    elif not path.exists() and not overwrite and any(_intact(p) for p in _leftovers(path) if p != writing):
        raise FileExistsError(f"a save to {path} was interrupted and left a certificate beside it: load it "
                              "(Certificate.load recovers it) or pass overwrite=True (CLI: --overwrite)")
    elif path.exists():
        if not is_certificate(path):
            what = "a file" if path.is_file() else "a folder that is not a certificate (or holds other files)"
            raise FileExistsError(f"{path} is {what}: a certificate is written only to a new path or over a "
                                  "certificate, so nothing of yours is deleted; choose another path")
        if not overwrite:
            raise FileExistsError(f"a certificate is already at {path}: pass overwrite=True (CLI: --overwrite) "
                                  "to replace it")
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise NotADirectoryError(f"cannot write {path}: {ancestor} is a file")
    try:  # a real probe: os.access says yes to root everywhere, /proc included
        os.rmdir(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".safe-gym-probe", dir=ancestor))
    except OSError as e:
        raise PermissionError(f"cannot write {path}: {ancestor} does not take new folders ({e.strerror})") from None
    return path


def write(path, fill: Callable[[Path], dict], *, overwrite: bool = False) -> Path:
    """Write a certificate folder at ``path``: ``fill(folder)`` writes its files there and returns
    the manifest (without its own hash), then the folder replaces ``path`` crash-safely."""
    if not isinstance(overwrite, bool):
        raise TypeError(f"overwrite must be True or False, got {overwrite!r}")
    path = check_target(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    new = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".safe-gym-new", dir=path.parent))
    try:
        manifest = fill(new)
        _check_contents(path, manifest)  # what load would refuse is never written
        manifest["manifest_sha256"] = manifest_hash(manifest)
        (new / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        _settle(new)
        check_target(path, overwrite, writing=new)  # again: something may have appeared meanwhile
        _swap(new, path)
    except BaseException:
        shutil.rmtree(new, ignore_errors=True)
        raise
    for leftover in _leftovers(path):  # of saves interrupted before this one
        shutil.rmtree(leftover, ignore_errors=True)
    return path


def _ours(folder: Path) -> bool:
    """A leftover this module made: nothing in it but a certificate's files (a probe: nothing)."""
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return False
    if folder.name.endswith("probe"):
        return not names
    partial = re.compile(r"\.(value|h_net|u_net)\.safetensors\.[A-Za-z0-9_]{8}\.tmp")  # a write cut short
    return all(n in CERTIFICATE_FILES or partial.fullmatch(n) for n in names)


def locate(path) -> Path:
    """``path``, after putting back the certificate of a save interrupted between its two renames."""
    path = Path(path)
    if path.exists():
        return path
    complete = [p for p in _leftovers(path) if _intact(p)]
    if not complete:
        raise FileNotFoundError(f"no certificate at {path}")
    # The save wrote its new folder completely before the first rename: prefer it.
    best = max(complete, key=lambda p: (p.name.endswith("new"), p.stat().st_mtime))
    try:
        os.rename(best, path)
    except OSError:  # another process recovered it first, or a read-only place: read it where it is
        return path if path.exists() else best
    warnings.warn(f"{path}: recovered the certificate of an interrupted save ({best.name.rsplit('-', 1)[1]} "
                  "version)",
                  stacklevel=3)
    return path


def read_manifest(path: Path) -> dict:
    """The manifest of the certificate folder ``path``, checked: its hash, every file's hash and
    name, and its contents as data (finite threshold, ordered boxes, finite tensors)."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not a certificate directory ({MANIFEST}: {e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: unknown certificate format {_get(manifest, 'format')!r}")
    if manifest.get("manifest_sha256") != manifest_hash(manifest):
        raise ValueError(f"{path}/{MANIFEST} was edited or damaged: its content hash does not match")
    files = manifest.get("files")
    if not isinstance(files, dict) or not files:
        raise ValueError(f"{path}/{MANIFEST}: 'files' must name the certificate's files, got {files!r}")
    for name, digest in files.items():
        if not isinstance(name, str) or Path(name).name != name or name in ("", ".", "..", MANIFEST):
            raise ValueError(f"{path}/{MANIFEST}: file name {name!r} is not a plain name inside the folder")
        if not (path / name).is_file() or sha256(path / name) != digest:
            raise ValueError(f"{path}/{name} is missing, truncated or edited: its SHA-256 does not match")
        _check_tensors(path / name)
    unlisted = sorted({p.name for p in path.iterdir()} - set(files) - {MANIFEST})
    if unlisted:  # a file the manifest does not name would be read unchecked (a u_net dropped in)
        raise ValueError(f"{path} holds files its manifest does not name ({', '.join(unlisted)}): not loaded")
    _check_contents(path, manifest)
    return manifest


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def manifest_hash(manifest: dict) -> str:
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


# -- helpers -----------------------------------------------------------------------------

def _swap(new: Path, path: Path) -> None:
    if path.is_dir() and not any(path.iterdir()):
        os.rmdir(path)
    if not path.exists():
        os.rename(new, path)
        _sync_dir(path.parent)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".safe-gym-old", dir=path.parent))
    os.rmdir(old)  # the name is reserved; the rename takes it
    os.rename(path, old)
    os.rename(new, path)
    _sync_dir(path.parent)
    shutil.rmtree(old, ignore_errors=True)  # the new certificate is in place: a stale copy is no failure


def _settle(folder: Path) -> None:
    """One mode for all the files (the umask's, like any file the user writes) and the data
    on disk before the folder is renamed into place."""
    mask = os.umask(0)
    os.umask(mask)
    for f in folder.iterdir():
        os.chmod(f, 0o666 & ~mask)
        with open(f, "rb") as handle:
            os.fsync(handle.fileno())
    os.chmod(folder, 0o777 & ~mask)
    _sync_dir(folder)


def _sync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # platforms that cannot open a folder
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _leftovers(path: Path) -> list[Path]:
    pattern = re.compile(_LEFTOVER.format(name=re.escape(path.name)))
    if not path.parent.is_dir():
        return []
    return [p for p in path.parent.iterdir()
            if pattern.fullmatch(p.name) and p.is_dir() and not p.is_symlink() and _ours(p)]


def _intact(folder: Path) -> bool:
    try:
        read_manifest(folder)
        return True
    except ValueError:
        return False


def _check_tensors(file: Path) -> None:
    """Every floating tensor of a safetensors file finite."""
    try:
        with safe_open(str(file), framework="pt") as f:
            for key in f.keys():  # noqa: SIM118 - safe_open is not a mapping
                t = f.get_tensor(key)
                if t.is_floating_point() and not torch.isfinite(t).all():
                    raise ValueError(f"{file}: tensor {key!r} holds NaN or infinite values")
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - any parse failure: a damaged file
        raise ValueError(f"{file} is not a readable safetensors file: {e}") from None


def _check_contents(path: Path, m: dict) -> None:
    where = f"{path}/{MANIFEST}"
    try:
        number("threshold", m.get("threshold"))
        for key in ("epsilon", "beta"):
            if m.get(key) is not None:
                number(key, m[key], low=0, high=1, low_open=True, high_open=True)
        problem = m["problem"]
        if not isinstance(problem, dict):
            raise ValueError(f"problem must be a table of the boxes and horizon, got {problem!r}")
        for kind in ("state", "control"):
            low, high = problem[f"{kind}_low"], problem[f"{kind}_high"]
            if not isinstance(low, list) or not isinstance(high, list) or len(low) != len(high) or not low:
                raise ValueError(f"{kind}_low and {kind}_high must be lists of one length, got {low!r}, {high!r}")
            for i, (lo, hi) in enumerate(zip(low, high)):
                if number(f"{kind}_low[{i}]", lo) >= number(f"{kind}_high[{i}]", hi):
                    raise ValueError(f"{kind} box is not ordered at {i}: low {lo} >= high {hi}")
        n = len(problem["state_low"])
        dims = problem["periodic_dims"]
        if not isinstance(dims, list) or not all(isinstance(d, int) and 0 <= d < n for d in dims):
            raise ValueError(f"periodic_dims must be state indices below {n}, got {dims!r}")
        if problem.get("horizon") is not None:
            number("horizon", problem["horizon"], low=0, low_open=True)
        if not isinstance(m.get("method"), str) or not isinstance(m.get("value_kind"), str):
            raise ValueError(f"method and value_kind must be names, got {m.get('method')!r}, {m.get('value_kind')!r}")
    except (KeyError, TypeError, ValueError) as e:
        detail = f"missing {e}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{where} does not describe a usable certificate: {detail}") from None


def _get(manifest, key):
    return manifest.get(key) if isinstance(manifest, dict) else None
