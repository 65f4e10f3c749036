# towerwatch developer commands. `make test` builds .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test demo lint reproduce bench bench-deps clean system-deps

DEMO_DIR ?= .demo
DEMO_PORT ?= 8080

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,dev]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The whole product on the simulated pair, from a fresh state directory; Ctrl-C stops it.
demo: $(STAMP)
	rm -rf $(DEMO_DIR)
	$(BIN)/towerwatch demo --workdir $(DEMO_DIR) --port $(DEMO_PORT)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy

reproduce: $(STAMP)
	$(BIN)/towerwatch reproduce --out report

# Every benchmark prints its Markdown section; together they make docs/benchmarks.md.
bench: $(STAMP) system-deps bench-deps
	{ printf '# Benchmarks\n\nRegenerate with `make bench` (about 15 minutes). Medians; ratios are measured in one run.\n\n'; \
	  $(BIN)/python benchmarks/run_geometry.py --seeds 100; \
	  $(BIN)/python benchmarks/run_capture.py; \
	  $(BIN)/python benchmarks/run_render.py; \
	  $(BIN)/python benchmarks/run_cycle.py --cycles 20; \
	  $(BIN)/python benchmarks/run_api.py; } > docs/benchmarks.md.tmp
	mv docs/benchmarks.md.tmp docs/benchmarks.md

# Debian packages the tests use: ffmpeg (ffprobe checks the simulated RTSP stream).
system-deps:
	@command -v ffprobe >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null; \
	  else echo "ffprobe missing: run 'sudo apt-get install ffmpeg' (tests that need it skip)"; fi; }

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache report build src/*.egg-info

# wrk drives the API benchmark (benchmarks/run_api.py); only `make bench` needs it.
bench-deps:
	@command -v wrk >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && apt-get install -y -qq --no-install-recommends wrk >/dev/null; \
	  else echo "wrk missing: run 'sudo apt-get install wrk' (benchmarks/run_api.py needs it)"; fi; }
