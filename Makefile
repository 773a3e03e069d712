# One command each for a newcomer; both create .venv and install what they need on first use.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install --upgrade pip
	# torch 2.13.0 is a CPU build kept on local disk on the project's machines; elsewhere pip
	# downloads it (CPU wheels: add --index-url for PyTorch's CPU index if you want to avoid CUDA).
	$(VENV)/bin/pip install --no-compile torch==2.13.0
	$(VENV)/bin/pip install --no-compile -e '.[sb3,test]'
	# pip byte-compiles the ~15,000 installed modules one after the other; compileall does it
	# on every core (the whole install 132 -> 122 s here, back to back). Failures (test files of
	# other packages written for another Python) only mean those files compile when imported,
	# so they are ignored.
	-$(VENV)/bin/python -m compileall -q -j 0 $(VENV)/lib > /dev/null 2>&1
	touch $(STAMP)

.PHONY: setup lint test test-all train
setup: $(STAMP)

# XLA's compiled programs are kept in .jax_cache/ (JAX's persistent compilation cache), so a
# second run of the tests skips most of the compilation that dominates them. Small programs
# are kept too (no minimum compile time): the two pytest workers and the command-line
# subprocesses of the tests would otherwise each compile the same few thousand eager
# operations again.
JAX_CACHE := JAX_COMPILATION_CACHE_DIR=$(CURDIR)/.jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0

# The fast suite (a few minutes on a 2-core machine): everything but the tests marked slow, in
# two pytest-xdist workers (most of the time is XLA compilation, one core per program).
test: $(STAMP)
	$(JAX_CACHE) $(VENV)/bin/python -m pytest tests -m "not slow" -n 2

# Everything, the long trainings marked slow included, in two workers (what CI runs). The slow
# tests go first (tests/conftest.py) and each worker takes one test at a time (--maxschedchunk 1),
# so that neither worker is left with a long test at the end.
test-all: $(STAMP)
	$(JAX_CACHE) $(VENV)/bin/python -m pytest tests -n 2 --maxschedchunk 1

# ruff's default checks (pyproject.toml [tool.ruff]) on the code, tests, benchmarks and scripts;
# CI runs it before the tests.
lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks scripts

train: $(STAMP)
	$(VENV)/bin/wavefront-rl train $(ARGS)
