# Two commands set everything up: `make run` and `make test` create .venv when it is missing.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench bench-train clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,ray,slurm]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/python runners/run.py experiment=paper

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 --dist loadfile  # two workers, each test file on one (tests/conftest.py)

lint: $(STAMP)  # the project's code is not in ruff format's layout (hand-wrapped at 120); lint is the check
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/sim_throughput.py

clean-venv:
	rm -rf $(VENV)

bench-train: $(STAMP)
	$(BIN)/python benchmarks/train_throughput.py
