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

# three workers on the two cores (many tests wait on a daemon or on real time; four were 15 s faster but the
# 100 ms stop bound and the simulator's timing failed beside them in CI runs): tests use their own ports and data
# directories; a module's tests stay on one worker (its daemon is started once). The real-time physics
# tests (tests/realtime/, marker realtime) run afterwards, as beside the other tests' load the MuJoCo tracking
# error grew past the certified tube: the MuJoCo groups (xdist_group, each a daemon and a simulator of its own,
# a third of a core each) side by side, then the modules marked alone (the 50 Hz retarget stream) with nothing
# else beside them: three workers, each a daemon and a kinematic simulator of its own (27 -> 19 s on two, 15-17 s
# on three in 11 of 11 runs; they passed beside a busy core too). Last, one at a time, the tests marked solo,
# which load the machine on purpose (a viewer process looping 22 MB checks: beside it the retarget stream
# missed its switch points). `.venv/bin/python -m pytest tests/x.py` runs one module alone.
test: $(STAMP)
	$(BIN)/python -m pytest -n 3 --dist loadfile -m "not realtime" --ignore=tests/realtime
	$(BIN)/python -m pytest -n 2 --dist loadgroup -m "not alone and not solo" tests/realtime
	$(BIN)/python -m pytest -n 3 --dist load -m alone tests/realtime
	$(BIN)/python -m pytest -m solo tests/realtime

bench: $(STAMP)
	$(BIN)/python -m benches

clean:
	rm -rf $(VENV) .demo
