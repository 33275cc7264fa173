PY ?= .venv/bin/python
PIP ?= .venv/bin/pip
HAND_DAPG_DIR ?= $(abspath ../shared/data/hand_dapg)
export HAND_DAPG_DIR

.PHONY: install test test-fast tasks data-door clean

# One command installs everything into .venv (torch first, so no CUDA build is pulled in).
install:
	test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[block,dev]"

# The whole test suite (about 10 minutes on 2 cores at most).
test:
	$(PY) -m pytest -q

test-fast:
	$(PY) -m pytest -q -m "not slow"

tasks:
	$(PY) -m bench.tasks

# Quick preset of the main job so far: a small DAPG-regenerated door expert set.
data-door:
	$(PY) -m data_collection.adroit --task door --source dapg --episodes 100

clean:
	rm -rf .pytest_cache build *.egg-info
