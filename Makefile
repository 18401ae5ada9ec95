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

test: setup
	$(VENV)/bin/python -m pytest -q

# Renders and simulates its inputs once (cached in benchmarks/.cache/; the 60 s recording takes
# several minutes), then times everything in one run; see benchmarks/run.py.
bench: setup
	MJCA_BENCH_VIA_MAKE=1 $(VENV)/bin/python benchmarks/run.py

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .hypothesis
