# `make demo` and `make test` each set everything up idempotently on a fresh Debian machine.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo test lint clean system-deps

system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || \
	     (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)); \
	  else \
	    echo "open3d needs libusb-1.0-0: run 'sudo apt-get install -y libusb-1.0-0'"; exit 1; \
	  fi; \
	fi

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON)"; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

setup: system-deps $(STAMP)

demo: setup
	$(BIN)/tipseg demo --out demo-out

# Two pytest workers share the two cores: passive OpenMP waiting stops torch's threads spinning while the
# other worker holds a core (measured 5-60x on forward passes under load, docs/performance.md).
test: setup
	OMP_WAIT_POLICY=PASSIVE $(BIN)/python -m pytest -n 2 tests

lint: setup
	$(BIN)/ruff check src tests

clean:
	rm -rf $(VENV) demo-out
