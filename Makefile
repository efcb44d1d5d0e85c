# teleop-bridge: `make demo` runs the bridge on simulated devices, `make test` runs the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The whole dependency set, pinned with hashes (`make lock` writes it from pyproject.toml).
LOCK := requirements.lock
# `make lock` runs this uv, in a venv of its own (uv is not part of the bridge's environment).
UV_VERSION := 0.13.15
LOCK_VENV ?= .venv-lock
LOCK_EXTRAS := --extra test

.PHONY: demo test test-sim-can bench lock lock-upgrade mutate clean

# Installs exactly the locked versions (hashes checked), then the project itself without
# dependencies and without build isolation (the locked setuptools builds it: nothing unpinned
# is fetched).
$(STAMP): pyproject.toml $(LOCK)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --require-hashes -r $(LOCK)
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

# Resolve the lock from pyproject.toml (every extra the tests need): one version of each package
# for every platform and Python >= 3.11. The versions already in the lock are kept where they still
# fit (a new dependency adds its packages, nothing else moves); `make lock-upgrade` takes the
# newest versions within the bounds. Re-runnable at any time; commit the result.
lock:
	test -x $(LOCK_VENV)/bin/uv || { $(PY) -m venv $(LOCK_VENV) && $(LOCK_VENV)/bin/python -m pip install -q 'uv==$(UV_VERSION)'; }
	if [ -f $(LOCK) ]; then cp $(LOCK) $(LOCK).tmp; fi
	$(LOCK_VENV)/bin/uv pip compile pyproject.toml $(LOCK_EXTRAS) --universal --python-version 3.11 \
		--fork-strategy fewest --generate-hashes --no-header --quiet $(LOCK_ARGS) -o $(LOCK).tmp
	{ echo '# The whole dependency set of teleop-bridge, pinned with hashes: `make lock` writes it from'; \
	  echo '# pyproject.toml (uv pip compile $(LOCK_EXTRAS) --universal --python-version 3.11 --fork-strategy fewest).'; \
	  echo '# Install: pip install --require-hashes -r $(LOCK), then pip install --no-deps .'; \
	  cat $(LOCK).tmp; } > $(LOCK)
	rm -f $(LOCK).tmp

lock-upgrade:
	$(MAKE) lock LOCK_ARGS=--upgrade

demo: $(STAMP)
	$(BIN)/teleop-bridge run

test: $(STAMP)
	$(BIN)/python -m pytest

# The two sim-can runs on the real clock (left out of `make test`: they starve next to the suite)
test-sim-can: $(STAMP)
	TELEOP_BRIDGE_SIM_CAN=1 $(BIN)/python -m pytest tests/test_can_integration.py

bench: $(STAMP)
	$(BIN)/teleop-bridge bench controller
	$(BIN)/teleop-bridge bench loop

# Mutation testing (slow, not in CI): controllers/, the watchdogs (bridge/watchdogs.py) and
# Bridge._check / Bridge._check_enabling. One worker; the run stops (SIGINT, results so far kept)
# after MUTATE_TIMEOUT seconds. Pick mutants by name glob, e.g.
#   make mutate MUTATE_ARGS='controllers.geometry.*'
# Then `$(BIN)/mutmut show NAME` prints a mutant's diff.
# The kernels (controllers/kernels.py) run as plain Python there (NUMBA_DISABLE_JIT=1): mutmut's
# trampolines cannot be compiled, and the mutants of the kernels are then tested like any other.
MUTATE_ARGS ?= 'controllers.*' 'bridge.watchdogs.*' 'bridge.teleop.xǁBridgeǁ_check*'
MUTATE_TIMEOUT ?= 7200
MUTATE_JOBS ?= 1

mutate: $(STAMP)
	$(BIN)/python -c 'import mutmut' 2>/dev/null || $(BIN)/python -m pip install -q 'mutmut==3.8.1'
	NUMBA_DISABLE_JIT=1 timeout -s INT -k 60 $(MUTATE_TIMEOUT) $(BIN)/mutmut run --max-children $(MUTATE_JOBS) $(MUTATE_ARGS); \
	rc=$$?; $(BIN)/python tools/mutate_summary.py $(MUTATE_ARGS); \
	if [ $$rc = 124 ]; then echo "mutate: stopped after $(MUTATE_TIMEOUT) s; unchecked mutants remain"; else exit $$rc; fi

clean:
	rm -rf $(VENV) $(LOCK_VENV) runs .pytest_cache mutants
