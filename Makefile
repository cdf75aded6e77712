# The two commands of the README:
#   make reproduce   the quick preset of every experiment, then the report
#   make test        the test suite
# Both create .venv and install what they need.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
# Which torch the venv gets, if it has none yet (see README, "Install"):
# - by default TORCH_PIN from pip's configured index: on the CI and development machines
#   that is a CPU wheel kept on disk;
# - on another Linux machine without CUDA, `make TORCH_INDEX=https://download.pytorch.org/whl/cpu`
#   takes the CPU wheel from PyTorch's index (pip's default index would bring the CUDA build);
# - on a GPU machine, install your CUDA build of torch into .venv first: make keeps it,
#   since nfwm needs only torch>=2.3.
TORCH_PIN ?= torch==2.13.0
TORCH_INDEX ?=
PYTEST_ARGS ?=
# Test processes (pytest-xdist), each test file in one of them; each test runs one torch thread
# (tests/conftest.py). 2 fits the 2-core CI machine; 0 runs every test in this process.
PYTEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest -n $(PYTEST_WORKERS) --dist loadfile
# `make reproduce SEEDS=10` runs the quick grid with the paper's 10 seeds (default: the preset's 3).
SEEDS ?=

.PHONY: test test-fast lint reproduce bench clean venv

# The package with what its commands need (the figures' viz extra): all `make reproduce` installs.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_PIN)" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(PY) -m pip install -q -e ".[viz]"
	touch $@

# Plus the test extras (pytest, ruff, the optional tools the tests exercise), for test and lint.
$(VENV)/.installed-test: $(VENV)/.installed
	$(PY) -m pip install -q -e ".[test]"
	touch $@

venv: $(VENV)/.installed-test

test: $(VENV)/.installed-test
	$(PYTEST) $(PYTEST_ARGS)

lint: $(VENV)/.installed-test
	$(VENV)/bin/ruff check src bench tests
	$(VENV)/bin/ruff format --check src bench tests

test-fast: $(VENV)/.installed-test
	$(PYTEST) -m "not slow" $(PYTEST_ARGS)

reproduce: $(VENV)/.installed
	$(VENV)/bin/nfwm reproduce --preset quick --runs runs --jobs 2 $(if $(SEEDS),--seeds $(SEEDS))

bench: $(VENV)/.installed
	$(PY) bench/worlds.py

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info src/*.egg-info
