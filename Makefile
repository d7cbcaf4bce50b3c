# unibtf: two commands do all the set-up on a fresh machine.
#   make demo   installs into .venv and runs the main job on the embedded default
#   make test   installs (with the test extras, chromium, libllvm19), runs `make lint`, then the tests
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
TSTAMP  := $(VENV)/.installed-test
SYSSTAMP:= $(VENV)/.installed-system

.PHONY: demo lint test test-fast bench install install-test system-deps database database-mixed database-ptmix database-full clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch==2.13.0 takes the CPU wheel that lies on disk here; a bare `torch` would pull CUDA.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e .
	@# build the native CPU kernels now (once per machine, cached) and say how it went
	$(BIN)/python -c "from unibtf.model.native import describe; print(describe())"
	touch $@

install: $(STAMP)

# Debian packages for the real renderer and browser tests (skipped when not root / no apt).
$(SYSSTAMP): | $(BIN)/python
	@if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	  (dpkg -s libllvm19 chromium >/dev/null 2>&1) || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 chromium >/dev/null) \
	  || echo "warning: could not install libllvm19/chromium; mitsuba and browser tests will skip"; \
	else echo "note: not root or no apt-get; mitsuba and browser tests may skip"; fi
	touch $@

system-deps: $(SYSSTAMP)

$(TSTAMP): $(STAMP) $(SYSSTAMP)
	$(BIN)/pip install -q -e '.[all]'
	touch $@

install-test: $(TSTAMP)

demo: $(STAMP)
	$(BIN)/unibtf demo

# The gates (pyproject.toml): ruff on the whole tree, mypy on the public API.
lint: $(TSTAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q

test-fast: $(TSTAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# The procedural databases (docs/synth.md; resumable: rerun to finish or extend one).
WORLD ?= data/world
database: $(STAMP)
	$(BIN)/unibtf make-database data/db --preview

# the 7 Bonn classes x 12 draws at rings81 and at Dome 1 (about 12 GB): what the shipped
# k = 256's span is trained on (unibtf train-span data/mixed; MODEL_CARD.md)
database-mixed: $(STAMP)
	$(BIN)/unibtf make-database data/mixed --sampling rings81 ubo2014

# data/mixed (hard links, no copy) plus Mitsuba's path-traced renders of the same 84 draws at
# rings81 (about 31 minutes on 2 cores, 6.7 GB): the database the shipped k = 256 spans both sources on
database-ptmix: database-mixed $(TSTAMP)
	test -e data/ptmix || cp -al data/mixed data/ptmix
	$(BIN)/unibtf make-database data/ptmix --source mitsuba --sampling rings81 --workers 2

database-full: $(TSTAMP)
	$(BIN)/unibtf make-database $(WORLD) --classes all --count 24 --sampling rings81 sparse --preview
	$(BIN)/unibtf make-database $(WORLD) --classes all --indices 1 2 3 4 5 12 --sampling ubo2014
	$(BIN)/unibtf make-database $(WORLD) --classes all --indices 1 2 3 4 5 12 --source mitsuba \
	    --sampling rings81 sparse --preview

bench: $(TSTAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info
