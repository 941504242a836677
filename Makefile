# The README's two commands: `make run` (set up, then run the daemon on the MuJoCo
# backend) and `make test` (set up, then lint, type-check and pass every test).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: setup run test lint unit vcan systemd system-deps clean mutate

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,view]'
	$(BIN)/python -m tests.foxglove_schemas $(VENV)/foxglove-schemas.json  # for the tests
	touch $@

setup: $(STAMP)

run: setup
	$(BIN)/wmmd run $(ARGS)

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports  # the layer order: [tool.importlinter] in pyproject.toml

# pytest exits 5 when it collected nothing: for us that is a failure, said as such.
PYTEST = run() { $(BIN)/pytest "$$@"; rc=$$?; if [ $$rc -eq 5 ]; then \
	echo "make test: pytest collected no tests: failing" >&2; return 1; fi; return $$rc; }; run

unit: setup
	@$(PYTEST) -q -m "not vcan and not systemd" $(ARGS)

# The vcan tests on a real vcan0: the host's when it has one, else inside User-Mode-Linux.
vcan: setup system-deps
	$(BIN)/python -m tests.vcan

# The shipped unit under a real systemd (PID 1 in User-Mode-Linux); skips loudly without UML.
systemd: setup system-deps
	@$(PYTEST) -q -m systemd tests/systemd

test: lint unit vcan systemd

# Mutation testing (mutmut, config in pyproject.toml, figures in docs/mutation.md): the safety
# checks, the CAN backend's supervision and the FNN's training path, against a fast subset of
# the host tests; not part of `make test` (its duration: docs/mutation.md). Starts afresh;
# mutants/ (gitignored) is left for `mutmut results` and `mutmut show NAME`.
MUTANTS := 'wmmd.safety.*' 'drivers.canopen.heartbeat.*' 'drivers.canopen.supervision.*' \
	'drivers.canopen.recovery.*' \
	$(foreach f,supervise_cycle check_silence detected _lost _quick_stop_now \
	  _describe_not_operational _reset_fault _reconfigure,'drivers.canopen.backend.*$(f)__mutmut_*') \
	'wmmd.fnn.ekf.*' 'wmmd.fnn.model.*learn__mutmut_*' 'wmmd.fnn.model.*_filter_step__mutmut_*' \
	'wmmd.control.tracking.*_fnn_term__mutmut_*' 'wmmd.daemon.*_update__mutmut_*'
mutate: setup
	rm -rf mutants
	$(BIN)/mutmut run --max-children 2 $(MUTANTS)
	$(BIN)/mutmut results

# Debian packages the tests need beyond Python: User-Mode-Linux (a kernel with vcan), kmod,
# systemd (systemd-analyze, and the PID 1 of the service tests), iproute2, can-utils (candump
# records the vcan tests' bus traffic), patchelf (points a newer UML kernel fetched by
# tests/uml at its own glibc where the distribution's kernel does not boot), chromium (the
# headless browser of the view's tests, tests/integration/test_view.py), nodejs (npm fetches
# Foxglove's JSON schemas the recording's tests validate against: tests/foxglove_schemas.py).
SYSTEM_PACKAGES := user-mode-linux kmod systemd iproute2 can-utils patchelf chromium nodejs
system-deps:
	@if command -v linux.uml >/dev/null && command -v modprobe >/dev/null \
	    && command -v systemd-analyze >/dev/null && command -v ip >/dev/null \
	    && command -v candump >/dev/null && command -v patchelf >/dev/null \
	    && command -v chromium >/dev/null && command -v npm >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing $(SYSTEM_PACKAGES) (apt)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	    --no-install-recommends $(SYSTEM_PACKAGES) >/dev/null; \
	else echo "!!! $(SYSTEM_PACKAGES) not installed and not installable here (not root):" \
	  "the vcan and systemd tests will be skipped" >&2; fi

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache out
