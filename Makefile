# Two entry points, each doing all of its own set-up on a fresh Debian machine:
#   make demo   - the main job: a short tour of the ops, then the NRSfM demo (trains the full
#                 model, the C3DPO baseline and "without GPA" on a bundled real sequence, ~3 min)
#   make test   - the test suite
# Variables: VENV (default .venv), PYTHON (interpreter that creates it, default python3),
# TORCH_SPEC (default torch==2.13.0, the CPU wheel; set TORCH_SPEC= to keep the torch already
# in VENV, e.g. your own CUDA build), EIGEN_INCLUDE_DIR (folder with Eigen/Core).
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
EIGEN_INCLUDE_DIR ?= /usr/include/eigen3
export EIGEN_INCLUDE_DIR

PY := $(VENV)/bin/python
PIP := $(PY) -m pip
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
DEPS_STAMP := $(VENV)/.procrustes-deps
BUILD_STAMP := $(VENV)/.procrustes-build
SOURCES := $(shell find csrc -name '*.h' -o -name '*.cuh' -o -name '*.cpp' -o -name '*.cu') setup.py pyproject.toml

.PHONY: demo test bench build clean

demo: $(BUILD_STAMP)
	$(PY) -m procrustes.demo
	$(PY) -m nrsfm_models demo

test: $(BUILD_STAMP)
	$(PY) -m pytest tests

bench: $(BUILD_STAMP)
	$(PIP) install -q "roma==1.8.0" matplotlib
	$(PY) benchmarks/procrustes_throughput.py

build: $(BUILD_STAMP)

$(EIGEN_INCLUDE_DIR)/Eigen/Core:
	@echo "Eigen 3 headers missing: installing Debian's libeigen3-dev"
	$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libeigen3-dev

$(DEPS_STAMP): pyproject.toml | $(EIGEN_INCLUDE_DIR)/Eigen/Core
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	if [ -n "$(TORCH_SPEC)" ]; then $(PIP) install -q "$(TORCH_SPEC)"; fi
	$(PIP) install -q numpy scipy matplotlib pytest hypothesis setuptools wheel ninja "roma==1.8.0"
	touch $@

# --no-build-isolation: the extension must compile against the torch installed above.
$(BUILD_STAMP): $(DEPS_STAMP) $(SOURCES)
	MAX_JOBS=2 $(PIP) install -q --no-build-isolation -e .
	touch $@

clean:
	rm -rf build *.egg-info procrustes/_C*.so $(BUILD_STAMP)
