# `make demo` and `make test` each create .venv if needed, install, and run.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1

.PHONY: demo test bench install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/motiond demo

# every core: tests use their own ports and data directories; a module's tests stay on one worker (its
# daemon is started once). The real-time physics tests (marker realtime) run alone afterwards: beside another
# worker's load the MuJoCo tracking error grew past the certified tube. `.venv/bin/python -m pytest tests/x.py`
# runs one module alone.
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile -m "not realtime"
	$(BIN)/python -m pytest -m realtime

bench: $(STAMP)
	$(BIN)/python -m benches

clean:
	rm -rf $(VENV) .demo
