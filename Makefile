PY ?= .venv/bin/python
PIP ?= .venv/bin/pip
HAND_DAPG_DIR ?= $(abspath ../shared/data/hand_dapg)
export HAND_DAPG_DIR

.PHONY: install test test-fast tasks data-door quick clean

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

# A small DAPG-regenerated door expert set (what `make quick` trains on).
data-door:
	$(PY) -m data_collection.adroit --task door --source dapg --episodes 100

# The main job on the quick preset: train and evaluate DexHandDiff on the 30-degree door goal.
quick:
	$(PY) -m bench.run --method dexhanddiff --task door_open30 --preset quick --data-source dapg

clean:
	rm -rf .pytest_cache build *.egg-info
