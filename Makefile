# keystate-bench — `make demo` runs the main job, `make test` lint (ruff, mypy) and the test suite.
# Both set everything up first (idempotent): .venv, CPU torch where there is no CUDA, the
# package in editable mode, and a Vulkan driver ManiSkill3 can use (Mesa >= 24 lavapipe).

PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
TORCH   ?= torch==2.13.0
STAMP   := $(VENV)/.setup-stamp
# pytest-xdist workers for `make test`: one per core, at most 4 (each holds torch and a simulator)
TEST_WORKERS ?= $(shell n=$$(nproc); [ $$n -gt 4 ] && n=4; echo $$n)

.PHONY: setup demo test test-fast test-slow lint report clean-venv

setup: $(STAMP)
	@bash scripts/ensure_vulkan.sh

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@$(BIN)/python -c "import torch" 2>/dev/null || { \
	  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then \
	    $(BIN)/pip install -q torch; \
	  else \
	    $(BIN)/pip install -q $(TORCH) || $(BIN)/pip install -q --index-url https://download.pytorch.org/whl/cpu torch; \
	  fi; }
	$(BIN)/pip install -q -e '.[dev]' 2>&1 | grep -v "is ignored" || true
	@$(BIN)/python -c "import bench, mani_skill, torch, mlflow, optuna" && touch $(STAMP)

demo: setup
	$(BIN)/bench run --method infocon --task StackCube

test: lint
	@bash scripts/ensure_postgres.sh
	$(BIN)/python -m pytest -q -x -n $(TEST_WORKERS) --dist loadgroup --durations=15

test-fast: setup
	$(BIN)/python -m pytest -q -m "not sim and not slow"

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

lint: setup
	$(BIN)/ruff check bench methods sweeps reports scripts tests
	$(BIN)/ruff format --check bench methods sweeps reports scripts tests
	$(BIN)/mypy

report: setup
	$(BIN)/bench report --out reports/latest

clean-venv:
	rm -rf $(VENV)
