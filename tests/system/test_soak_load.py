"""bench/soak.py and bench/load.py in a few seconds each (the real runs: `make soak`, `make
load`; figures in docs/reliability.md). Each starts its own processes on loopback, stops them,
and writes a report; here the report must show traffic answered and nothing lost."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.system.zenoh_helpers import ROOT

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def _run(module: str, tmp_path, *args: str) -> dict:
    out = tmp_path / f"{module}.json"
    res = subprocess.run(
        [sys.executable, "-m", f"bench.{module}", *args, "--json", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return json.loads(out.read_text())


def test_soak_runs_briefly_and_reports(tmp_path):
    r = _run(
        "soak", tmp_path, "--duration", "4", "--rate", "20", "--rss-every", "1", "--timeout", "10"
    )
    assert r["service_alive_at_end"]
    assert r["rss_mb"]["samples"] >= 3 and r["rss_mb"]["end"] > 10
    q, s = r["query"], r["stream"]
    assert q["sent"] >= 10 and q["lost"] == 0 and q["errors"] == 0 and q["p99_ms"] > 0
    assert s["answered"] >= 5 and s["lost"] == 0
    assert r["watcher"]["plans"] >= s["answered"] and r["watcher"]["invalid_plans"] == 0


def test_load_runs_briefly_and_reports(tmp_path):
    r = _run(
        "load", tmp_path, "--duration", "3", "--clients", "2", "--instances", "2",
        "--rate", "20", "--timeout", "10",
    )  # fmt: skip
    assert r["all_processes_alive_at_end"]
    base, loaded = r["baseline"], r["loaded"]
    assert base["clients"] == 1 and loaded["clients"] == 2
    assert base["sent"] >= 10 and base["lost"] == 0 and base["p99_ms"] > 0
    assert loaded["sent"] >= 20 and loaded["lost"] == 0 and loaded["errors"] == 0
    assert len(loaded["per_client_p99_ms"]) == 2 and r["p99_ratio"] > 0
