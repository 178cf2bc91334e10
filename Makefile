# Every target bootstraps .venv itself, so a fresh clone needs only `make run` or `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test test-all unit bench lint format schema clean system dashboard report fuzz soak load acados

# --no-compile: pip byte-compiles every file of every package it installs (20 of a fresh
# install's 38 s, Dec 21); Python compiles the modules a run imports, once, as it imports them.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q --no-compile -e '.[dev]'
	touch $(STAMP)

# acados (`bench --baseline acados`, tests/system/test_acados_baseline.py): its wheel vendors a
# casadi of its own, so it goes into a directory of its own, $(VENV)/acados-wheel, never into the
# venv's site-packages, where it would replace casadi==3.8.2 (bench/acados_env.py pins it).
ACADOS := $(VENV)/acados-wheel/.installed

$(ACADOS): $(STAMP) bench/acados_env.py
	$(PY) -m bench.acados_env
	touch $(ACADOS)

acados: $(ACADOS)

# Debian packages the browser test needs (chromium); a no-op when present.
system:
	bash scripts/install-system.sh

PROBLEM ?= problems/circle.yaml
run: $(STAMP)
	$(VENV)/bin/graphmpc run $(PROBLEM)

lint: $(STAMP)
	@echo "make: $$(date +%T) lint"
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# The suite's kernels compile into build/test-kernels at -O0 (tests/conftest.py); check shares
# them, two files at a time. The system tests on two pytest workers, one per core of the
# development machine: three were 18% faster but made real-time tests miss deadlines and
# telemetry timeouts (3 failures on a fresh clone, Dec 20 19:09). A test file per worker, so
# module fixtures start once. The unit tests (no processes, no deadlines) run beside them in a
# third pytest at idle priority ($(IDLE)), on the CPU the system tests leave while they wait on
# flights, sockets and the browser: a fresh clone's pytest went 342 s -> 293 s (Dec 21 04:23 /
# 04:34), the unit suite done in 145 s within it. `make test` leaves out the tests marked slow (pyproject.toml);
# `make test-all` runs every test.
# The Rust client builds beside that warm-up, so its test finds it built: inside pytest its
# build (28-42 s of CPU) overlapped the browser tests (Dec 20 22:04-22:41 fresh clones). Without
# cargo it is not built and its test skips; a failed build is its test's to report.
# $(call suite,LEVEL,PYTEST ARGS): the shipped problems checked, then pytest, at one -O level.
# The fleet's rovers share one kernel (their lines and starts are parameters): checked here too,
# or the fleet tests' vehicles build it cold inside pytest, each of their processes waiting on it
FLEET_KERNELS = problems/fleet/rover_a.yaml
# The unit suite's priority: SCHED_IDLE where chrt exists (below the swaps' nice-19 test
# compiles, which at nice 19 beside it ran 2x slower), else nice 19
IDLE = $(shell command -v chrt >/dev/null 2>&1 && echo chrt --idle 0 || echo nice -n 19)
CARGO_TARGET = $(or $(GRAPHMPC_CARGO_TARGET),$(HOME)/.cache/graphmpc/cargo-target)
rust_client = if command -v cargo >/dev/null 2>&1; then CARGO_TARGET_DIR=$(CARGO_TARGET) \
	cargo build -q --release --locked --manifest-path clients/rust/Cargo.toml || true; fi
# Each stage prints the clock as it starts (where a fresh clone's minutes go).
suite = echo "make: $$(date +%T) kernels and the Rust client"; ( $(rust_client) ) & rust=$$!; \
	ls problems/*.yaml $(FLEET_KERNELS) | GRAPHMPC_CACHE_DIR=build/test-kernels GRAPHMPC_KERNEL_OPT=$(1) \
	xargs -P 2 -n 4 $(VENV)/bin/graphmpc check; checked=$$?; wait $$rust; \
	echo "make: $$(date +%T) pytest"; mkdir -p build; [ $$checked -eq 0 ] && { \
	GRAPHMPC_KERNEL_OPT=$(1) $(IDLE) $(PY) -m pytest -q -p no:xdist --durations=10 $(2) \
	tests/unit > build/unit-suite.log 2>&1 & unit=$$!; \
	GRAPHMPC_KERNEL_OPT=$(1) $(PY) -m pytest -q -n 2 --dist loadfile --durations=25 $(2) \
	tests/system; system=$$?; wait $$unit; units=$$?; \
	echo "make: $$(date +%T) the unit suite (at idle priority, beside the system tests):"; \
	cat build/unit-suite.log; [ $$system -eq 0 ] && [ $$units -eq 0 ]; }
test: $(STAMP) $(ACADOS) system lint
	$(call suite,-O0,-m "not slow")

# The slow tier flies heavy kernels in real time: at -O0 a heavy swap mid-flight missed its 50 ms
# deadline three times in a row (Dec 20 19:33), so every test here runs on -O1 kernels.
test-all: $(STAMP) $(ACADOS) system lint
	$(call suite,-O1,)

# The fast loop: library tests only (no processes, sockets or browser), in seconds.
unit: $(STAMP)
	$(PY) -m pytest -q -n 2 -m "not slow" tests/unit

# Reliability (docs/reliability.md): the issue-11 fuzz (10,000 wire messages, 2,000 problem
# files) with issue 23's swap race (16 swaps) and kernel-cache cases, a 10-minute soak at 50 Hz
# and a load run of 8 clients against 4 services.
fuzz: $(STAMP)
	GRAPHMPC_FUZZ_MESSAGES=10000 GRAPHMPC_FUZZ_PROBLEMS=2000 GRAPHMPC_FUZZ_SWAPS=16 $(PY) -m pytest -q -s tests/system/test_fuzz_service.py

soak: $(STAMP)
	$(PY) -m bench.soak --duration 600 --rate 50 --json soak.json

load: $(STAMP)
	$(PY) -m bench.load --duration 60 --clients 8 --instances 4 --rate 100 --json load.json

bench: $(STAMP) $(ACADOS)
	$(VENV)/bin/graphmpc bench problems/circle.yaml --baseline casadi --baseline acados --baseline acados-sqp --ticks 200 --profile --json bench.json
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
	$(VENV)/bin/graphmpc bench problems/figure_eight.yaml --baseline casadi --baseline dfbc --baseline acados --ticks 320 --rate-lag 0.05 --wind 1.0 0.5 0
	$(VENV)/bin/graphmpc bench problems/figure_eight.yaml --baseline casadi --baseline dfbc --ticks 320 --rate-lag 0.05 --wind 1.0 0.5 0 --prepare
	$(VENV)/bin/graphmpc bench problems/multi_obstacle.yaml --baseline casadi --baseline acados --ticks 220
	$(VENV)/bin/graphmpc bench problems/multi_obstacle.yaml --baseline casadi --ticks 220 --prepare
	$(VENV)/bin/graphmpc bench problems/rover.yaml --baseline casadi --baseline acados --ticks 120
	$(VENV)/bin/graphmpc bench problems/rover.yaml --baseline casadi --ticks 120 --prepare
	$(VENV)/bin/graphmpc bench problems/cartpole.yaml --baseline casadi --baseline acados --ticks 120
	$(VENV)/bin/graphmpc bench problems/cartpole.yaml --baseline casadi --ticks 120 --prepare
	$(VENV)/bin/graphmpc bench problems/car.yaml --baseline casadi --baseline acados --ticks 120
	$(VENV)/bin/graphmpc bench problems/car.yaml --baseline casadi --ticks 120 --prepare
	$(VENV)/bin/graphmpc bench problems/quadrotor_expression.yaml --baseline casadi --baseline acados --ticks 200
	$(VENV)/bin/graphmpc bench problems/quadrotor_expression.yaml --baseline casadi --ticks 200 --prepare
	$(VENV)/bin/graphmpc bench problems/pendulum_on_cart.yaml --baseline casadi --ticks 100
	$(VENV)/bin/graphmpc bench problems/pendulum_on_cart.yaml --baseline casadi --ticks 100 --prepare
	$(PY) -m bench.compile_times problems/circle.yaml problems/pendulum_on_cart.yaml problems/chain_mass_3.yaml examples/acados/chain_mass_5.yaml
	$(VENV)/bin/graphmpc bench problems/chain_mass_3.yaml --baseline casadi --ticks 100
	$(VENV)/bin/graphmpc bench problems/chain_mass_3.yaml --baseline casadi --ticks 100 --prepare
	$(VENV)/bin/graphmpc bench examples/acados/chain_mass_5.yaml --baseline casadi --ticks 100
	$(PY) -m bench.acados_baseline examples/acados/chain_mass_5_per_mass.yaml --ticks 100 --controllers graphmpc graphmpc-rti acados acados-sqp
	$(VENV)/bin/graphmpc bench problems/attitude.yaml --baseline casadi --baseline acados --ticks 120
	$(VENV)/bin/graphmpc bench problems/hover.yaml --baseline casadi --baseline acados --ticks 120
	$(VENV)/bin/graphmpc bench problems/moving_obstacle.yaml --baseline casadi --baseline acados --ticks 200
	$(VENV)/bin/graphmpc bench problems/static_obstacle.yaml --baseline casadi --baseline acados --ticks 200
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
