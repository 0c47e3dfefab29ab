# One entry point for setup, tests and benchmarks. Setup finds a Python >= 3.12 by
# itself (scripts/find_python.sh: PATH first, then pyenv) and installs the package
# editable, with its test extra, into .venv inside the project, after FFmpeg's shared libraries for
# torchcodec where the system's package manager can install them (scripts/install_ffmpeg.sh).
VENV := .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: setup demo test bench clean-venv

$(VENV)/.installed: pyproject.toml
	@scripts/install_ffmpeg.sh
	@test -x $(PY) || { py=$$(scripts/find_python.sh) && echo "creating $(VENV) with $$py" && $$py -m venv $(VENV); }
	$(PY) -m pip install -e ".[test]"
	@touch $@

setup: $(VENV)/.installed

demo: setup
	$(PY) scripts/demo.py

test: setup
	$(PY) -m pytest tests

bench: setup
	$(PY) benchmarks/bench_policy.py
	$(PY) benchmarks/bench_dataloader.py
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_scripted.py

clean-venv:
	rm -rf $(VENV)
