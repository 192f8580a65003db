# amrbridge — the two commands a user needs are `make run` and `make test`; each works alone on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test test-host test-vcan lint bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

## run: the embedded default (virtual CAN bus, built-in firmware simulator, Zenoh peer on 127.0.0.1:7447)
run: $(STAMP)
	$(BIN)/amrbridge run

## test: the whole suite — host tests, then the vcan tests (directly, or inside a small qemu VM)
test: test-host test-vcan

test-host: $(STAMP)
	$(BIN)/python -m pytest -m "not vcan" -q

test-vcan: $(STAMP)
	$(BIN)/python tests/vm/run_vcan_tests.py

lint: $(STAMP)
	$(BIN)/ruff check amrbridge tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) .cache build *.egg-info .pytest_cache .hypothesis
