# teleop-bridge: `make demo` runs the bridge on simulated devices, `make test` runs the tests.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench mutate clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/teleop-bridge run

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/teleop-bridge bench controller
	$(BIN)/teleop-bridge bench loop

# Mutation testing (slow, not in CI): controllers/, the watchdogs (bridge/watchdogs.py) and
# Bridge._check / Bridge._check_enabling. One worker; the run stops (SIGINT, results so far kept)
# after MUTATE_TIMEOUT seconds. Pick mutants by name glob, e.g.
#   make mutate MUTATE_ARGS='controllers.geometry.*'
# Then `$(BIN)/mutmut show NAME` prints a mutant's diff.
MUTATE_ARGS ?= 'controllers.*' 'bridge.watchdogs.*' 'bridge.teleop.xǁBridgeǁ_check*'
MUTATE_TIMEOUT ?= 7200
MUTATE_JOBS ?= 1

mutate: $(STAMP)
	$(BIN)/python -c 'import mutmut' 2>/dev/null || $(BIN)/python -m pip install -q 'mutmut==3.8.1'
	timeout -s INT -k 60 $(MUTATE_TIMEOUT) $(BIN)/mutmut run --max-children $(MUTATE_JOBS) $(MUTATE_ARGS); \
	rc=$$?; $(BIN)/python tools/mutate_summary.py $(MUTATE_ARGS); \
	if [ $$rc = 124 ]; then echo "mutate: stopped after $(MUTATE_TIMEOUT) s; unchecked mutants remain"; else exit $$rc; fi

clean:
	rm -rf $(VENV) runs .pytest_cache mutants
