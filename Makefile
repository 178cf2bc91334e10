# Every target bootstraps .venv itself, so a fresh clone needs only `make run` or `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test unit bench lint format schema clean system dashboard report fuzz soak load

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# Debian packages the browser test needs (chromium); a no-op when present.
system:
	bash scripts/install-system.sh

PROBLEM ?= problems/circle.yaml
run: $(STAMP)
	$(VENV)/bin/graphmpc run $(PROBLEM)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

test: $(STAMP) system lint
	$(VENV)/bin/graphmpc check problems/*.yaml
	$(PY) -m pytest -q

# The fast loop: library tests only (no processes, sockets or browser), in seconds.
unit: $(STAMP)
	$(PY) -m pytest -q tests/unit

# Reliability (docs/reliability.md): the issue-11 fuzz (10,000 wire messages, 2,000 problem
# files), a 10-minute soak at 50 Hz and a load run of 8 clients against 4 services.
fuzz: $(STAMP)
	GRAPHMPC_FUZZ_MESSAGES=10000 GRAPHMPC_FUZZ_PROBLEMS=2000 $(PY) -m pytest -q -s tests/system/test_fuzz_service.py

soak: $(STAMP)
	$(PY) -m bench.soak --duration 600 --rate 50 --json soak.json

load: $(STAMP)
	$(PY) -m bench.load --duration 60 --clients 8 --instances 4 --rate 100 --json load.json

bench: $(STAMP)
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --profile --json bench.json
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --profile --prepare
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --prepare --hard
	$(PY) -m bench.solver_modes problems/circle.yaml --ticks 200
	$(PY) -m bench.solver_modes problems/circle.yaml --ticks 200 --prepare
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --sweep iterations=1,2,3
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --sweep iterations=1,2,3 --prepare
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --sweep horizon=10,20,40,80,100
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --sweep horizon=10,20,40,80,100 --prepare
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --sweep obstacles=0,1,4,16,32
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --ticks 200 --sweep obstacles=0,1,4,16,32 --prepare
	$(VENV)/bin/graphmpc bench problems/figure_eight.yaml --baseline casadi --baseline dfbc --ticks 320 --rate-lag 0.05 --wind 1.0 0.5 0
	$(VENV)/bin/graphmpc bench problems/figure_eight.yaml --baseline casadi --baseline dfbc --ticks 320 --rate-lag 0.05 --wind 1.0 0.5 0 --prepare
	$(VENV)/bin/graphmpc bench problems/multi_obstacle.yaml --baseline casadi --ticks 220
	$(VENV)/bin/graphmpc bench problems/multi_obstacle.yaml --baseline casadi --ticks 220 --prepare
	$(VENV)/bin/graphmpc bench problems/rover.yaml --baseline casadi --ticks 120
	$(VENV)/bin/graphmpc bench problems/rover.yaml --baseline casadi --ticks 120 --prepare
	$(VENV)/bin/graphmpc bench problems/cartpole.yaml --baseline casadi --ticks 120
	$(VENV)/bin/graphmpc bench problems/cartpole.yaml --baseline casadi --ticks 120 --prepare
	$(VENV)/bin/graphmpc bench problems/car.yaml --baseline casadi --ticks 120
	$(VENV)/bin/graphmpc bench problems/car.yaml --baseline casadi --ticks 120 --prepare
	$(VENV)/bin/graphmpc bench problems/quadrotor_expression.yaml --baseline casadi --ticks 200
	$(VENV)/bin/graphmpc bench problems/quadrotor_expression.yaml --baseline casadi --ticks 200 --prepare
	$(PY) -m bench.scenarios
	$(VENV)/bin/graphmpc bench problems/circle.yaml --zenoh --ticks 300 --clients 1
	$(VENV)/bin/graphmpc bench problems/circle.yaml --zenoh --ticks 300 --clients 4

report: $(STAMP)
	$(VENV)/bin/graphmpc report --out docs

dashboard: $(STAMP)
	$(VENV)/bin/graphmpc dashboard --connect tcp/127.0.0.1:7447 --port 8080

schema: $(STAMP)
	$(VENV)/bin/graphmpc schema

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
