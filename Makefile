# startrack: the README's commands.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup demo test bench peers clean
setup:
	scripts/setup.sh

demo: setup
	$(VENV)/bin/startrack demo -o out/demo

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

peers:
	scripts/setup.sh --peers

bench: setup
	$(PY) benchmarks/run.py

clean:
	rm -rf $(VENV) out build *.egg-info
