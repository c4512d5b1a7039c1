# Set-up and checks. `make demo` and `make test` work on a fresh machine with Python 3.11 and network access to PyPI.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all lint bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev]'
	# bytecode of the editable install (pip compiles none; where PYTHONDONTWRITEBYTECODE=1 Python never writes it)
	$(BIN)/python -m compileall -q src/avlips
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/avlips demo -o demo-out

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy

# make test: everything but the tests marked slow (a few minutes); make test-all (CI): the slow ones too.
test: lint
	$(BIN)/python -m pytest -q -m "not slow"

test-all: test
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/engine.py
	$(BIN)/python benchmarks/extract.py
	$(BIN)/python benchmarks/animate.py

clean:
	rm -rf $(VENV) demo-out
