# Every target sets itself up: a fresh machine needs only `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
# The CPU wheel by default; CUDA users override, e.g. `make test TORCH_SPEC='torch>=2.3'`.
TORCH_SPEC ?= torch==2.13.0
# pip only finds these by backtracking (mujoco 4.1.0 needs a mujoco-core that is not published)
PINS ?= mujoco==4.0.1 dm-control==1.0.52
EXTRAS ?= dev
PYTEST_ARGS ?=

BIN := $(VENV)/bin
STAMP := $(VENV)/.flatwm-$(EXTRAS)

.PHONY: setup test test-slow bench demo lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[$(EXTRAS)]" "$(TORCH_SPEC)" $(PINS)
	touch $@

setup: $(STAMP)

# pytest exits 5 when it collected nothing: that is a failure here, not a pass.
test: setup
	@$(BIN)/python -m pytest -m "not slow" -n 2 --dist loadscope $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

test-slow: setup
	@$(BIN)/python -m pytest -m slow $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test-slow: pytest collected no tests" >&2; exit 1; fi; exit $$rc

bench: setup
	$(BIN)/python benchmarks/sam_overhead.py
	$(BIN)/python benchmarks/tdmpc2.py
	$(BIN)/python benchmarks/kernels.py
	$(BIN)/python benchmarks/threads.py
	$(BIN)/python benchmarks/twister.py
	$(BIN)/python benchmarks/humanoidbench.py

demo: setup
	$(BIN)/python examples/demo.py

lint: setup
	$(BIN)/python -m ruff check src tests benchmarks examples

clean:
	rm -rf $(VENV) build dist src/*.egg-info .pytest_cache
