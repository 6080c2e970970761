"""Certificate folders on disk: never over what is not a certificate, crash-safe replacement,
contents checked as data. No env, no solve: certificates made by hand on a 3 x 3 grid."""

import json
import sys
import warnings
from pathlib import Path

import pytest
import torch

from reach.grid import Grid, GridValue
from safe_gym import Certificate

sys.path.insert(0, str(Path(__file__).parent))
from crash_harness import killed_at, steps_of  # noqa: E402

PROBLEM = {"state_low": [-1.0, -1.0], "state_high": [1.0, 1.0], "control_low": [-1.0], "control_high": [1.0],
           "periodic_dims": [], "horizon": 1.0, "state_names": None}


def tiny(threshold: float, fill: float = 0.0) -> Certificate:
    value = GridValue(Grid([-1, -1], [1, 1], (3, 3)), torch.full((3, 3), fill), 1.0)
    return Certificate(value, "ham-ca", PROBLEM, threshold=threshold, epsilon=1e-3, beta=1e-10)


def test_save_refuses_what_is_not_a_certificate_and_deletes_nothing(tmp_path):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("mine")
    for target in (notes, tmp_path / "notes" / "todo.txt"):
        with pytest.raises(FileExistsError, match="nothing of yours is deleted"):
            tiny(0.1).save(target, overwrite=True)
    assert (notes / "todo.txt").read_text() == "mine"
    cert = tiny(0.1).save(tmp_path / "c.cert")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        tiny(0.2).save(cert)
    (cert / "my-notes.md").write_text("kept")  # a certificate folder holding the user's file is theirs now
    with pytest.raises(FileExistsError, match="not a certificate"):
        tiny(0.2).save(cert, overwrite=True)
    (cert / "my-notes.md").unlink()
    tiny(0.2).save(cert, overwrite=True)
    assert Certificate.load(cert).threshold == 0.2
    with pytest.raises(NotADirectoryError, match="is a file"):
        tiny(0.1).save(notes / "todo.txt" / "c.cert")


def test_a_failed_save_leaves_nothing_and_spares_siblings(tmp_path):
    sibling = tmp_path / "c.cert.tmp"  # the user's, named like the old temporary folder
    sibling.mkdir()
    (sibling / "data.csv").write_text("1,2")
    broken = tiny(0.1)
    broken.value_function.save = lambda path: (_ for _ in ()).throw(OSError("disk full"))
    with pytest.raises(OSError, match="disk full"):
        broken.save(tmp_path / "c.cert")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.cert.tmp"] and (sibling / "data.csv").exists()
    tiny(0.1).save(tmp_path / "c.cert")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.cert", "c.cert.tmp"]


def test_files_of_a_certificate_share_one_mode(tmp_path):
    import os

    cert = tiny(0.1).save(tmp_path / "c.cert")
    mask = os.umask(0)
    os.umask(mask)
    assert {p.stat().st_mode & 0o777 for p in cert.iterdir()} == {0o666 & ~mask}  # like any file the user writes
    assert cert.stat().st_mode & 0o777 == 0o777 & ~mask  # not mkdtemp's 0700


def test_only_a_saves_own_leftovers_are_cleared_or_recovered(tmp_path):
    """A folder of the user's named like a leftover is neither deleted nor put in place."""
    backup = tmp_path / ".mine.cert.20240501.safe-gym-old"
    backup.mkdir()
    (backup / "thesis.tex").write_text("mine")
    tiny(0.1).save(tmp_path / "mine.cert")
    assert (backup / "thesis.tex").read_text() == "mine"
    with pytest.raises(FileNotFoundError):
        Certificate.load(tmp_path / "other.cert")
    (tmp_path / "mine.cert" / "u_net.safetensors").write_bytes(b"dropped in")  # never read unchecked
    with pytest.raises(ValueError, match="does not name"):
        Certificate.load(tmp_path / "mine.cert")


def test_a_save_over_an_interrupted_swap_needs_overwrite(tmp_path):
    target = tiny(0.1).save(tmp_path / "c.cert")
    target.rename(tmp_path / ".c.cert.abcd1234.safe-gym-old")  # killed between the two renames
    with pytest.raises(FileExistsError, match="interrupted"):
        tiny(0.2).save(target)
    assert tiny(0.2).save(target, overwrite=True) and Certificate.load(target).threshold == 0.2


def test_a_symbolic_link_is_refused(tmp_path):
    real = tiny(0.1).save(tmp_path / "real.cert")
    (tmp_path / "link.cert").symlink_to(real)
    with pytest.raises(FileExistsError, match="symbolic link"):
        tiny(0.2).save(tmp_path / "link.cert", overwrite=True)
    assert Certificate.load(real).threshold == 0.1


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="the crash test forks")
def test_a_save_killed_at_any_step_leaves_the_old_or_the_new_certificate(tmp_path):
    """Kill the replacement of a certificate (threshold 0.1 -> 0.2) just before each of its
    filesystem steps: the path then loads, as one of the two, every time."""
    dry = tiny(0.1).save(tmp_path / "dry.cert")
    steps = steps_of(lambda: tiny(0.2).save(dry, overwrite=True))
    assert {"mkdtemp", "rename", "fsync", "rmtree", "save_file", "write_text"} <= set(steps)
    target = tmp_path / "c.cert"
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    seen = []
    for k in range(len(steps)):
        tiny(0.1).save(target, overwrite=True)
        assert killed_at(lambda: tiny(0.2).save(target, overwrite=True), k), f"not killed at step {k}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a recovery says so; here it is expected
            seen.append(Certificate.load(target).threshold)
        assert seen[-1] in (0.1, 0.2), f"killed before step {k} ({steps[k]}): {seen[-1]}"
    tiny(0.2).save(target, overwrite=True)  # a save that finishes clears what the killed ones left
    assert seen[0] == 0.1 and seen[-1] == 0.2 and Certificate.load(target).threshold == 0.2
    leftovers = sorted(p.name for p in tmp_path.iterdir())
    assert leftovers == ["c.cert", "dry.cert", "notes.txt"] and notes.read_text() == "mine"


def test_an_interrupted_swap_is_recovered_on_load(tmp_path):
    """Between the two renames no folder is at the path; load puts the new one back."""
    target = tiny(0.1).save(tmp_path / "c.cert")
    new = tiny(0.2).save(tmp_path / ".c.cert.abcd1234.safe-gym-new")
    target.rename(tmp_path / ".c.cert.efgh5678.safe-gym-old")
    with pytest.warns(UserWarning, match="recovered"):
        assert Certificate.load(target).threshold == 0.2
    assert target.is_dir() and not new.exists()
    with pytest.raises(FileNotFoundError, match="no certificate at"):
        Certificate.load(tmp_path / "other.cert")


def rewrite(folder: Path, edit) -> None:
    """Edit a saved manifest and recompute its hash, as someone with write access could."""
    from safe_gym.certificate_files import manifest_hash

    manifest = json.loads((folder / "manifest.json").read_text())
    edit(manifest)
    manifest["manifest_sha256"] = manifest_hash(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(threshold=float("nan")), "threshold must be a finite number"),
    (lambda m: m.update(threshold="high"), "threshold must be a number"),
    (lambda m: m.update(epsilon=0.0), "epsilon must be a number in"),
    (lambda m: m["problem"].update(state_low=[2.0, -1.0]), "not ordered at 0"),
    (lambda m: m["problem"].update(state_high=[1.0]), "one length"),
    (lambda m: m["problem"].update(periodic_dims=[5]), "periodic_dims"),
    (lambda m: m["problem"].update(horizon=-1.0), "horizon must be a number > 0"),
    (lambda m: m.update(files={"/etc/hostname": m["files"]["value.safetensors"]}), "not a plain name"),
    (lambda m: m.update(files={"../value.safetensors": m["files"]["value.safetensors"]}), "not a plain name"),
    (lambda m: m.pop("problem"), "missing 'problem'"),
], ids=["nan-threshold", "text-threshold", "zero-epsilon", "unordered-box", "short-box", "periodic-range",
        "negative-horizon", "absolute-file", "parent-file", "no-problem"])
def test_a_loaded_certificate_is_checked_as_data(tmp_path, edit, match):
    cert = tiny(0.1).save(tmp_path / "c.cert")
    rewrite(cert, edit)
    with pytest.raises(ValueError, match=match):
        Certificate.load(cert)


def test_a_value_file_holding_nan_is_refused_even_with_matching_hashes(tmp_path):
    from safe_gym.certificate_files import sha256

    cert = tiny(0.1).save(tmp_path / "c.cert")
    tiny(0.1, fill=float("nan")).value_function.save(cert / "value.safetensors")
    rewrite(cert, lambda m: m["files"].update({"value.safetensors": sha256(cert / "value.safetensors")}))
    with pytest.raises(ValueError, match="NaN or infinite"):
        Certificate.load(cert)
