# The two commands of the README:
#   make quickstart   set up .venv and run the main job
#   make test         set up .venv with the test tools and run the test suite
# and, for the documentation site (docs/, mkdocs.yml):
#   make docs         build it with mkdocs --strict into build/site (a broken link fails)
#
# torch: a CPU build (torch==2.13.0) unless an NVIDIA GPU answers nvidia-smi; asking pip for a
# plain "torch" on a CPU machine would pull a multi-GB CUDA build.

PYTHON ?= python3
# pytest-xdist workers: the integration tests spend most of their time waiting on their processes
TEST_WORKERS ?= 2
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: quickstart test docs setup setup-test bench clean

quickstart: setup
	$(BIN)/pbrl quickstart

# --durations: the slowest tests, printed at the end, to keep the suite within its 10 minutes
test: setup-test
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=15

# mkdocs comes with the test tools (pyproject's `test` extra includes `docs`)
docs: setup-test
	$(BIN)/mkdocs build --strict -d build/site

bench: setup-test
	$(BIN)/python tests/benchmarks/bench_envs.py

setup: $(VENV)/.installed
setup-test: $(VENV)/.installed-test

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then \
		$(BIN)/python -m pip install -q torch; \
	else \
		$(BIN)/python -m pip install -q torch==2.13.0; \
	fi
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
