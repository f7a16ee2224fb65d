# Two commands do everything on a fresh machine with Python 3.11 and pip:
#   make demo   creates .venv, runs the main job on a bundled sample, says where the output is
#   make test   creates .venv and runs the whole test suite
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    := out

.PHONY: demo test lint venv samples bench screenshot clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null || { echo "error: Python >= 3.11 not found; run make PYTHON=/path/to/python3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,cluster,report]'
	@touch $(STAMP)

DEMO_LOG := data_samples/drone-flight.mcap

# The paper's method (tdoa-kf) beside the best offline one (tdoa-smooth) in one summary and one .rrd.
demo: $(STAMP)
	@mkdir -p $(OUT)
	$(BIN)/uwb-replay $(DEMO_LOG) --method tdoa-kf,tdoa-smooth \
		--estimates $(OUT)/drone-flight.parquet --rrd $(OUT)/drone-flight.rrd
	@echo
	@echo "Output is in $(OUT)/: the estimates of both methods drone-flight.parquet and the Rerun recording"
	@echo "drone-flight.rrd. Open the recording with:  $(BIN)/rerun $(OUT)/drone-flight.rrd"

test: $(STAMP) lint
	$(BIN)/python -m pytest

# Style, types and the layering contract (pyproject.toml); part of make test.
lint: $(STAMP)
	$(BIN)/ruff check workbench recorders analyses tests benchmarks
	$(BIN)/mypy workbench recorders analyses
	$(BIN)/lint-imports

samples: $(STAMP)
	$(BIN)/python -m workbench.cli.samples data_samples

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_codec.py
	$(BIN)/python benchmarks/bench_log.py
	$(BIN)/python benchmarks/bench_sim.py
	$(BIN)/python benchmarks/bench_solvers.py
	$(BIN)/python benchmarks/bench_replay.py
	$(BIN)/python benchmarks/bench_rerun.py
	$(BIN)/python benchmarks/bench_twr.py
	$(BIN)/python benchmarks/bench_track.py
	$(BIN)/python benchmarks/bench_clock_id.py
	$(BIN)/python benchmarks/bench_import.py
	$(BIN)/python benchmarks/bench_record.py
	$(BIN)/python benchmarks/bench_startup.py
	$(BIN)/python benchmarks/bench_live.py

# The README picture: tdoa and tdoa-kf over the paper room at 300 ms, rendered headless
# (installs Mesa's software Vulkan driver when missing).
screenshot: $(STAMP)
	bash tools/screenshot.sh

clean:
	rm -rf $(VENV) $(OUT)
