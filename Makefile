# Entry points for a fresh machine with only Python (3.11) and the package registries.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cksum requirements.txt | cut -d' ' -f1)
OUT    ?= out

.PHONY: help venv demo test lint typecheck unit bench clean build

help:
	@echo "make demo   - run the main job (writes $(OUT)/demo)"
	@echo "make test   - ruff, mypy and the whole pytest suite"
	@echo "make bench  - VPC solve-time benchmark (quick mode)"

$(STAMP): requirements.txt
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "spiral_avoid needs CPython 3.11 (the ros-jazzy-* wheels are cp311); set PYTHON=python3.11")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	rm -f $(VENV)/.installed-*
	touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m spiral_avoid.demo --out $(OUT)/demo

lint: $(STAMP)
	$(PY) -m ruff check spiral_avoid test scripts

typecheck: $(STAMP)
	$(PY) -m mypy spiral_avoid

unit: $(STAMP)
	$(PY) -m pytest -q test

test: lint typecheck unit

bench: $(STAMP)
	$(PY) -m spiral_avoid.bench.vpc --quick

build: $(STAMP)
	. $(VENV)/bin/activate && colcon build --base-paths . --build-base build --install-base install

clean:
	rm -rf $(OUT) build install log .mypy_cache .ruff_cache .pytest_cache
