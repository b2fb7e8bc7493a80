# Two commands do all the set-up on a fresh machine: `make serve` and `make test`.
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
HOST    ?= 127.0.0.1
PORT    ?= 8000

.PHONY: serve test lint venv-serve venv-dev clean data gallery

# Runtime only (no torch): what the service needs.
$(BIN)/.serve-installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel
	$(BIN)/pip install -q -e '.[serve]'
	touch $@

# Everything the tests need: serve + train (torch 2.13.0 CPU) + dev tools.
$(BIN)/.dev-installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel
	$(BIN)/pip install -q -e '.[serve,train,dev]'
	touch $(BIN)/.serve-installed $@

venv-serve: $(BIN)/.serve-installed
venv-dev: $(BIN)/.dev-installed

serve: $(BIN)/.serve-installed
	$(BIN)/uvicorn service.app:app --host $(HOST) --port $(PORT)

lint: $(BIN)/.dev-installed
	$(BIN)/ruff check .

test: $(BIN)/.dev-installed
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

gallery: $(BIN)/.dev-installed
	$(BIN)/python -m model_core.synth gallery --out docs/img

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
