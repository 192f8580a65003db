# amrbridge — the two commands a user needs are `make run` and `make test`; each works alone on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# `make run` installs what running needs; `make test` (and lint, bench) adds the test extras on top.
RUN_STAMP  := $(VENV)/.installed-run
TEST_STAMP := $(VENV)/.installed-test
# host-test workers (pytest-xdist): the suite mostly waits on a bridge, a bus or a peer, so 3 on 2 cores halves
# its time; TEST_WORKERS=0 runs it in this one process
TEST_WORKERS ?= 3

.PHONY: run test test-host test-vcan lint bench clean venv

venv: $(TEST_STAMP)

$(RUN_STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(TEST_STAMP): $(RUN_STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

## run: the embedded default (virtual CAN bus, built-in firmware simulator, Zenoh peer on 127.0.0.1:7447)
run: $(RUN_STAMP)
	$(BIN)/amrbridge run

## test: the whole suite — host tests (a wheel installed into a fresh venv among them), then the vcan tests
## (directly, or inside a small qemu VM)
test: test-host test-vcan

test-host: $(TEST_STAMP)
	$(BIN)/python -m pytest -m "not vcan" -q -n $(TEST_WORKERS) --dist worksteal

test-vcan: $(TEST_STAMP)
	$(BIN)/python tests/vm/run_vcan_tests.py

## lint: ruff (private access included) and mypy on amrbridge/ (configured in pyproject.toml)
lint: $(TEST_STAMP)
	$(BIN)/ruff check amrbridge tests benchmarks
	$(BIN)/mypy

bench: $(TEST_STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) .cache build dist *.egg-info .pytest_cache .hypothesis .mypy_cache
