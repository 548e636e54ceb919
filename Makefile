# The README's two commands: `make demo` (the main job) and `make test` (the whole suite).
# Both set themselves up: a virtual environment with the project and its test extras, and the pinned
# Node packages (real MicroPython as WebAssembly, the VDA 5050 JSON schemas).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
NODE_DIR := tools/node

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed $(NODE_DIR)/node_modules/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

$(NODE_DIR)/node_modules/.installed: $(NODE_DIR)/package.json $(NODE_DIR)/package-lock.json
	cd $(NODE_DIR) && npm ci --no-audit --no-fund --loglevel=error
	touch $@

demo: setup
	$(BIN)/assistloc sim --scenario thesis-maze --report out/demo_report.json --plots out/plots

test: setup
	$(BIN)/python -m pytest -n 2 --timeout=600 tests

bench: setup
	mkdir -p bench/out
	# range_replay.py is a capture/replay tool with subcommands (docs/localization.md), not a benchmark
	for b in bench/[!_]*.py; do [ $$b = bench/range_replay.py ] && continue; \
		$(BIN)/python $$b --json bench/out/$$(basename $$b .py).json || exit 1; done

clean:
	rm -rf $(VENV) $(NODE_DIR)/node_modules out bench/out
