"""The README and docs/ as a user reads them: the site builds without a warning, every Python block
parses, what it imports exists, and the keywords it passes to the package's functions are theirs
(tests/test_docs_run.py runs them, the README's quickstart as written)."""

import ast
import importlib
import inspect
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.M | re.S)


def python_blocks(text: str) -> list[str]:
    return [m.group(1) for m in BLOCK.finditer(text)]


def _imported(tree: ast.Module, names: dict) -> None:
    """Bind each imported name to its object, raising where a module or name does not exist."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                module = importlib.import_module(a.name)  # `import a.b` binds a, `import a.b as c` binds a.b
                root = a.name.split(".")[0]
                names[a.asname or root] = module if a.asname else importlib.import_module(root)
        elif isinstance(node, ast.ImportFrom):
            module = importlib.import_module(node.module)
            for a in node.names:
                if not hasattr(module, a.name):  # a submodule imported by name
                    importlib.import_module(f"{node.module}.{a.name}")
                names[a.asname or a.name] = getattr(module, a.name)


def _resolve(func: ast.expr, names: dict):
    """The object a call's dotted name (``safe_gym.adapt``) denotes, where its root was imported."""
    chain = []
    while isinstance(func, ast.Attribute):
        chain.append(func.attr)
        func = func.value
    if not isinstance(func, ast.Name) or func.id not in names:
        return None
    obj = names[func.id]
    for attr in reversed(chain):
        assert hasattr(obj, attr), f"{func.id}.{'.'.join(reversed(chain))}: {obj!r} has no {attr!r}"
        obj = getattr(obj, attr)
    return obj


def _check_keywords(tree: ast.Module, names: dict) -> None:
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        obj = _resolve(node.func, names)
        if obj is None or not callable(obj):
            continue
        try:
            params = inspect.signature(obj).parameters
        except (TypeError, ValueError):  # a builtin without a signature
            continue
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            continue
        for kw in node.keywords:
            assert kw.arg is None or kw.arg in params, f"{ast.unparse(node.func)} takes no {kw.arg}="


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_python_blocks_parse_import_and_call_with_real_keywords(page):
    names: dict = {}  # a page's blocks continue one another
    for code in python_blocks(page.read_text()):
        tree = ast.parse(code)
        _imported(tree, names)
        _check_keywords(tree, names)


def test_docs_site_builds_without_warnings(tmp_path):
    if shutil.which("mkdocs", path=str(Path(sys.executable).parent)) is None:
        pytest.skip("mkdocs is not installed (the dev extra installs it)")
    done = subprocess.run([str(Path(sys.executable).parent / "mkdocs"), "build", "--strict", "-q", "-d",
                           str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
