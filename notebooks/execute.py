"""Run every notebook top to bottom and store it with its outputs (what the docs render).

    python notebooks/execute.py [name.ipynb ...]     # all of them by default; minutes each

Each runs in a temporary folder (they write certificates beside themselves), at the size it
documents; the test suite executes the same notebooks (tests/test_notebooks.py).
"""

import os
import sys
import tempfile
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent


def execute(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    nb = nbformat.from_dict(nbformat.validator.normalize(nb)[1])  # cell ids, as nbformat 5 wants them
    with tempfile.TemporaryDirectory() as work:
        nbclient.NotebookClient(nb, timeout=1200, kernel_name="python3",
                                resources={"metadata": {"path": work}}).execute()
    new = path.with_name(f".{path.name}.new")  # a run killed mid-write leaves the stored notebook whole
    nbformat.write(nb, new)
    os.replace(new, path)


if __name__ == "__main__":
    for name in sys.argv[1:] or sorted(p.name for p in HERE.glob("*.ipynb")):
        print(name, flush=True)
        execute(HERE / name)
