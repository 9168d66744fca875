# Two commands work on a fresh machine: `make demo` (set up + run the demo) and `make test` (set up + run the tests).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.vqff-installed

.PHONY: setup demo test lint clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), sys.version' 2>/dev/null || \
		{ echo "vqff_ns needs Python >= 3.11 (found $(PYTHON)); set PYTHON=/path/to/python3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first: the only torch/torchvision pair that works with nerfstudio here (see docs/architecture.md).
	$(PY) -m pip install -q torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/ns-vqff demo --output-dir demo

test: setup
	$(PY) -m pytest -q -ra -n auto --dist loadgroup

lint: setup
	$(VENV)/bin/ruff check vqff_ns tests benchmarks
	$(VENV)/bin/ruff format --check vqff_ns tests benchmarks

clean:
	rm -rf $(VENV) demo .pytest_cache
