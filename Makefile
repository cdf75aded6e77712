# The two commands of the README:
#   make reproduce   the quick preset of every experiment, then the report
#   make test        the test suite
# Both create .venv and install what they need.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
# The CPU build of torch that this machine kind keeps on disk. GPU users install
# their own build first (see README); pip then keeps it, since nfwm needs torch>=2.3.
TORCH_PIN ?= torch==2.13.0
PYTEST_ARGS ?=
# `make reproduce SEEDS=10` runs the quick grid with the paper's 10 seeds (default: the preset's 3).
SEEDS ?=

.PHONY: test test-fast lint reproduce bench clean venv

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_PIN)"
	$(PY) -m pip install -q -e ".[test]"
	touch $@

venv: $(VENV)/.installed

test: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check src bench tests
	$(VENV)/bin/ruff format --check src bench tests

test-fast: $(VENV)/.installed
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

reproduce: $(VENV)/.installed
	$(VENV)/bin/nfwm reproduce --preset quick --runs runs --jobs 2 $(if $(SEEDS),--seeds $(SEEDS))

bench: $(VENV)/.installed
	$(PY) bench/worlds.py

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info src/*.egg-info
