# Two entry points for a fresh clone: `make demo` (the main job on the bundled data) and
# `make test` (the whole suite). Both create .venv on first use.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
DEMO_OUT ?= out/demo

.PHONY: venv demo test lint clean chromium

$(BIN)/simdex: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: the CPU wheel; an unpinned torch pulls a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray]'
	touch $(BIN)/simdex

venv: $(BIN)/simdex

demo: venv
	$(BIN)/simdex demo --out $(DEMO_OUT)

chromium:
	@command -v chromium >/dev/null 2>&1 || { apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

test: venv chromium
	$(BIN)/pytest -q -n 2 --durations=15

lint: venv
	$(BIN)/ruff check src tests

clean:
	rm -rf $(VENV) out
