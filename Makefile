# The README's two commands: `make run` (set up, then run the daemon on the MuJoCo
# backend) and `make test` (set up, then lint, type-check and pass every test).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: setup run test lint unit vcan system-deps clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

setup: $(STAMP)

run: setup
	$(BIN)/wmmd run $(ARGS)

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy

# pytest exits 5 when it collected nothing: for us that is a failure, said as such.
unit: setup
	@$(BIN)/pytest -q -m "not vcan and not systemd" $(ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests: failing" >&2; exit 1; fi; \
	exit $$rc

# The vcan tests on a real vcan0: the host's when it has one, else inside User-Mode-Linux.
vcan: setup system-deps
	$(BIN)/python -m tests.vcan

test: lint unit vcan

# Debian packages the tests need beyond Python: User-Mode-Linux (a kernel with vcan) and kmod.
system-deps:
	@if command -v linux.uml >/dev/null && command -v modprobe >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing user-mode-linux kmod (apt)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	    --no-install-recommends user-mode-linux kmod >/dev/null; \
	else echo "!!! user-mode-linux is not installed and cannot be installed here: vcan tests will be skipped" >&2; fi

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache out
