# Every target bootstraps .venv itself, so a fresh clone needs only `make run` or `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test bench lint format schema clean system

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# Debian packages the browser test needs (chromium); a no-op when present.
system:
	bash scripts/install-system.sh

run: $(STAMP)
	$(VENV)/bin/graphmpc run problems/circle.yaml

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

test: $(STAMP) system lint
	$(VENV)/bin/graphmpc check problems/*.yaml
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --json bench.json

schema: $(STAMP)
	$(VENV)/bin/graphmpc schema

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
