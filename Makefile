PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
THREADS ?= 2
# make test runs the suite in JOBS pytest-xdist workers of one thread each: on 2 cores about 2x
# faster than one process of 2 threads (336 against 686 s, README; most tests are small, and small
# ops use threads poorly); loadgroup keeps the tests of one xdist_group (tests/conftest.py) on one worker
JOBS ?= $(THREADS)

.PHONY: install test demo clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev,sgbm,export]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -n $(JOBS) --dist loadgroup

demo: $(STAMP)
	OMP_NUM_THREADS=$(THREADS) $(BIN)/cststereo demo --out demo_out --overwrite

clean:
	rm -rf $(VENV) demo_out .pytest_cache
