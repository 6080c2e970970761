# The two commands of the README: `make demo` and `make test`. Both create the
# virtual environment on first use: CPU torch first (requirements/torch-cpu.txt),
# then the package with its dev extra.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench setup clean dist docs

setup: $(STAMP)

$(STAMP): pyproject.toml requirements/torch-cpu.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -r requirements/torch-cpu.txt
	$(BIN)/python -m pip install -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/safe-gym demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

# The release files (sdist and wheel, under dist/), checked as the index will read them.
dist: $(STAMP)
	rm -rf dist
	$(BIN)/python -m build --outdir dist .
	$(BIN)/twine check --strict dist/*

# The reference pages as a site (site/); the tests build it too, with --strict.
docs: $(STAMP)
	$(BIN)/mkdocs build --strict

bench: $(STAMP)
	$(BIN)/python bench/blackbox_throughput.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
