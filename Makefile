# Two entry points for a fresh clone: `make demo` (the main job on the bundled data) and
# `make test` (the whole suite). Both create .venv on first use.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
DEMO_OUT ?= out/demo

.PHONY: venv demo test lint clean chromium ffmpeg venv-lerobot test-lerobot

$(BIN)/simdex: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: the CPU wheel; an unpinned torch pulls a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray,view]'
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
	$(BIN)/ruff check src tests tests_lerobot

# A second environment with the real lerobot 0.4.4 and simdex side by side (Python 3.11).
# lerobot 0.4.4 needs torch < 2.11, so this one takes torch 2.9.1 from PyPI (a CUDA build on
# x86_64, several GB to download) and torchcodec 0.9 (the release built against torch 2.9; pip
# would take 0.10, which fails to load beside 2.9.1), and torchcodec needs FFmpeg's shared
# libraries (Debian's ffmpeg). Its integration tests live in tests_lerobot/, which the normal
# suite never collects. Measured run: docs/benchmarks.md, section lerobot-env.
LR_VENV := .venv-lerobot
LR_BIN := $(LR_VENV)/bin
LEROBOT ?= lerobot==0.4.4

$(LR_BIN)/.simdex-lerobot: pyproject.toml
	test -x $(LR_BIN)/python || $(PY) -m venv $(LR_VENV)
	$(LR_BIN)/pip install -q --upgrade pip
	$(LR_BIN)/pip install -q torch==2.9.1 torchvision==0.24.1 'torchcodec==0.9.*'
	$(LR_BIN)/pip install -q '$(LEROBOT)' -e '.[dev]'
	touch $@

ffmpeg:
	@ldconfig -p | grep -q libavutil || { apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null; }

venv-lerobot: $(LR_BIN)/.simdex-lerobot

test-lerobot: venv-lerobot ffmpeg
	$(LR_BIN)/python -c "import lerobot, simdex, torch; print('lerobot', lerobot.__version__, 'torch', torch.__version__)"
	$(LR_BIN)/pytest -q -c tests_lerobot/pytest.ini --durations=10 tests_lerobot

clean:
	rm -rf $(VENV) $(LR_VENV) out
