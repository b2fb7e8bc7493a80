# Two commands do all the set-up on a fresh machine: `make serve` and `make test`.
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
# `make serve` binds PCS_HOST / PCS_PORT when they are set (as `pcserve serve` does); HOST= / PORT= override both
HOST    ?= $(or $(PCS_HOST),127.0.0.1)
PORT    ?= $(or $(PCS_PORT),8000)
# the installers themselves, pinned like everything else (a fresh clone gets the same ones every time)
BOOTSTRAP := pip==26.3.1 setuptools==84.2.1 wheel==0.48.0

.PHONY: serve test lint venv-serve venv-dev clean gallery examples

# Runtime only (no torch): what the service needs.
$(BIN)/.serve-installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q $(BOOTSTRAP)
	$(BIN)/pip install -q -e '.[serve]'
	touch $@

# serve + the simulated scanners' ray caster (open3d, the `scan` extra): enough for `make examples`, still no torch.
$(BIN)/.scan-installed: $(BIN)/.serve-installed
	$(BIN)/pip install -q -e '.[serve,scan]'
	touch $@

# Everything the tests need: serve + train (torch 2.13.0 CPU, and scan) + dev tools.
$(BIN)/.dev-installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q $(BOOTSTRAP)
	$(BIN)/pip install -q -e '.[serve,train,dev]'
	touch $(BIN)/.serve-installed $(BIN)/.scan-installed $@

venv-serve: $(BIN)/.serve-installed
venv-dev: $(BIN)/.dev-installed

serve: $(BIN)/.serve-installed
	$(BIN)/uvicorn service.app:app --host $(HOST) --port $(PORT)

# the serving path (what `make serve` runs) is type-checked; training and evaluation code is not (yet)
TYPED   := service model_core/pipelines model_core/geometry

lint: $(BIN)/.dev-installed
	$(BIN)/ruff check .
	$(BIN)/mypy $(TYPED)

test: $(BIN)/.dev-installed
	$(BIN)/ruff check .
	$(BIN)/mypy $(TYPED)
	$(BIN)/python -m pytest

# the README's example requests (a held-out car's LiDAR crop and box, a scanned room) into examples/
examples: $(BIN)/.scan-installed
	$(BIN)/python -m model_core.synth examples --out examples

gallery: $(BIN)/.dev-installed
	$(BIN)/python -m model_core.synth gallery --out docs/img

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
