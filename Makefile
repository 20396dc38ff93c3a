# One entry point for set-up, tests and the demo. `make test` and `make demo` work on a fresh clone.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test image-test lint demo bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest

# The container image, built and run with podman (installs podman with apt-get where missing)
image-test: $(STAMP)
	$(BIN)/python -m pytest tests/image -m image -rs

lint: $(STAMP)
	$(BIN)/ruff check model datasets sim training index service tests bench
	$(BIN)/mypy

demo: $(STAMP)
	$(BIN)/python -m service.demo

bench: $(STAMP)
	$(BIN)/python bench/encoder.py
	$(BIN)/python bench/index.py
	$(BIN)/python bench/load.py

clean:
	rm -rf $(VENV) build *.egg-info
