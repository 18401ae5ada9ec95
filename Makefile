# Two commands do everything on a fresh machine (see README.md):
#   make demo   set up, then run mjca's main job on built-in defaults
#   make test   set up, then run the test suite
VENV ?= .venv

.PHONY: setup demo test bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/mjca demo

test: setup
	$(VENV)/bin/python -m pytest -q

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .hypothesis
