# `make run` and `make test` set themselves up on a fresh machine: a venv with the CPU torch pinned.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_PIN := torch==2.13.0

.PHONY: run test venv clean

$(BIN)/st3d-ld: setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH_PIN)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

# the tests also run ST3D's own tools on the CPU (tests/test_st3d_real.py): its extra packages
$(VENV)/.st3d-cpu: $(BIN)/st3d-ld
	$(BIN)/pip install --quiet -e '.[test,st3d-cpu]'
	touch $@

venv: $(BIN)/st3d-ld

run: venv
	$(BIN)/st3d-ld run

test: venv $(VENV)/.st3d-cpu
	$(BIN)/python -m pytest -q tests

clean:
	rm -rf $(VENV) .pytest_cache
