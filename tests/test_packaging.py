"""The wheel holds what a user runs: the three packages and the shipped weights, no research
scaffolding (the quadruped's training scripts live in research/, outside it)."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_names(tmp_path_factory) -> list[str]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout (its tracked files are what a release builds from)")
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in filter(None, tracked.decode().split("\0")):
        if (ROOT / name).is_file():  # a clean copy: no stale build/ folder to leak old modules
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(src),
                    "-w", str(out)], check=True, capture_output=True)
    (whl,) = out.glob("*.whl")
    return zipfile.ZipFile(whl).namelist()


def test_wheel_holds_the_packages_and_their_weights(wheel_names):
    tops = {n.split("/")[0] for n in wheel_names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"safe_gym", "reach", "envs"}
    for data in ("policy", "latent", "travel_policy", "travel_latent"):
        assert f"envs/quadruped/data/{data}.safetensors" in wheel_names


def test_wheel_holds_no_training_scaffolding(wheel_names):
    for script in ("train_policy", "distill", "train_latent"):
        assert not [n for n in wheel_names if n.endswith(f"/{script}.py")], script
    assert not [n for n in wheel_names if n.startswith(("research/", "tests/", "bench/", "docs/"))]


@pytest.mark.parametrize("name", ["envs", "reach"])
def test_a_users_package_of_the_same_name_is_named_on_import_not_used(tmp_path, name):
    (tmp_path / name).mkdir()
    (tmp_path / name / "__init__.py").write_text("")
    done = subprocess.run([sys.executable, "-c", "import safe_gym"], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode != 0
    assert f"'import {name}' finds {tmp_path / name / '__init__.py'}" in done.stderr
    assert "rename it or run from another folder" in done.stderr


FORBIDDEN = {"envs": {"reach", "safe_gym"}, "reach": {"gymnasium", "envs", "safe_gym"}}  # DESIGN.md's one-way rule


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_run_one_way(package):
    import ast

    wrong = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else []
            wrong += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in FORBIDDEN[package]]
    assert not wrong, wrong
