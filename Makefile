# Two commands do everything on a fresh machine (see README.md):
#   make demo   set up, then run mjca's main job on built-in defaults
#   make test   set up, then run the test suite
#   make bench  set up, then run the benchmark suite (writes benchmarks/RESULTS.md)
VENV ?= .venv

.PHONY: setup demo test bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/mjca demo

# One worker a core (pytest-xdist), whole files to a worker: a file's module fixtures (the
# simulated sessions its tests share) are made once.
test: setup
	$(VENV)/bin/python -m pytest -q -n auto --dist loadfile

# Renders and simulates its inputs once (cached in benchmarks/.cache/; the 60 s recording takes
# several minutes), then times everything in one run; see benchmarks/run.py.
bench: setup
	MJCA_BENCH_VIA_MAKE=1 $(VENV)/bin/python benchmarks/run.py

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .hypothesis
