# Two commands on a fresh clone: `make demo` and `make test`. Both create .venv on first use.
# `make docs` builds the guide (site/), `make docs-check` also runs the docs' long examples.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DOCS_STAMP := $(VENV)/.docs-installed

.PHONY: demo test lint bench docs docs-check clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]' -c constraints.txt
	touch $(STAMP)

$(DOCS_STAMP): $(STAMP) pyproject.toml constraints.txt
	$(BIN)/pip install --quiet -e '.[docs]' -c constraints.txt
	touch $(DOCS_STAMP)

demo: $(STAMP)
	$(BIN)/hetdat demo --out out/demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	mkdir -p out
	$(BIN)/hetdat bench engine --json | tee out/bench-engine.json

# The benchmark page regenerated from docs/bench/*.json, then the site built with --strict into site/.
docs: $(DOCS_STAMP)
	$(BIN)/python -m sim.bench.page
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

# The site, then every example of README.md and docs/ with the long ones (make test skips those).
docs-check: docs
	$(BIN)/python -m tests.docrunner  # every block and what is done with it (the not-run ones with their reason)
	HETDAT_DOCS_LONG=1 $(BIN)/python -m pytest -q tests/test_docs.py tests/test_docrunner.py tests/test_bench_page.py

clean:
	rm -rf $(VENV) out site .pytest_cache
