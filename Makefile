# The two commands a newcomer runs: `make demo` and `make test`.
# Both set up what they need (system packages, .venv with Python 3.12) and are safe to run twice.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
export HF_HUB_OFFLINE ?= 1
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup system venv constraints test test-slow demo demo-icl bench clean

setup: system venv

system:
	@bash scripts/setup_system.sh

# Python 3.12 is required by lerobot 0.6; find one without hard-coding a path.
# constraints.txt pins the exact versions that pass here (pyproject.toml keeps ranges); a change to
# either file re-installs.
$(STAMP): pyproject.toml constraints.txt
	@if [ ! -x $(PY) ]; then bash scripts/make_venv.sh $(VENV); fi
	$(PY) -m pip install -q -c constraints.txt --upgrade pip
	$(PY) -m pip install -c constraints.txt -e '.[test]'
	$(PY) -m pip check
	@touch $(STAMP)

venv: $(STAMP)

# Re-pin constraints.txt to what the venv holds now (after a dependency change that `make test` passes).
constraints:
	bash scripts/freeze_constraints.sh $(VENV)

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

demo: setup
	bash examples/demo.sh

# In-context imitation: CubeToZone, where only the prompt says which cube goes to which zone.
demo-icl: setup
	bash examples/demo_icl.sh

bench: setup
	$(PY) benchmarks/tokenizer_speed.py
	$(PY) benchmarks/policy_latency.py
	$(PY) benchmarks/env_throughput.py

clean:
	rm -rf outputs build *.egg-info
