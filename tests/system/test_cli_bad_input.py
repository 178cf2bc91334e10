"""No `graphmpc` command ends in a traceback on bad input: missing or broken files, NaN or
wrongly shaped state files, unknown flags. Each exits non-zero with a message."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CIRCLE = "problems/circle.yaml"

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("bad")
    out = {
        "yaml": "name: [unclosed\n",
        "list": "- 1\n- 2\n",
        "nan": '{"R": [1, 0, 0, 0], "p": [NaN, 0, 1], "v": [0, 0, 0]}',
        "shape": '{"R": [1, 0, 0, 0], "p": [2, 0], "v": [0, 0, 0]}',
        "array": "[1, 2, 3]",
        "text": '{"R": [1, 0, 0, 0], "p": ["a", 0, 1], "v": [0, 0, 0]}',
        "notjson": "{R: 1",
        "unknown": '{"R": [1, 0, 0, 0], "p": [2, 0, 1], "v": [0, 0, 0], "w": [1]}',
        "quat": '{"R": [2, 0, 0, 0], "p": [2, 0, 1], "v": [0, 0, 0]}',
    }
    paths = {}
    for name, text in out.items():
        p = d / f"{name}.{'yaml' if name in ('yaml', 'list') else 'json'}"
        p.write_text(text)
        paths[name] = str(p)
    paths["missing"] = str(d / "missing.yaml")
    return paths


CASES = [
    ("check", "{missing}"),
    ("check", "{yaml}"),
    ("check", "{list}"),
    ("check", "--bogus", CIRCLE),
    ("solve", "{missing}"),
    ("solve", "{yaml}"),
    ("solve", CIRCLE, "--state", "{nan}"),  # the IndexError without --json
    ("solve", CIRCLE, "--state", "{nan}", "--json"),
    ("solve", CIRCLE, "--state", "{shape}"),
    ("solve", CIRCLE, "--state", "{array}"),
    ("solve", CIRCLE, "--state", "{text}"),
    ("solve", CIRCLE, "--state", "{notjson}"),
    ("solve", CIRCLE, "--state", "{unknown}"),
    ("solve", CIRCLE, "--state", "{quat}"),
    ("solve", CIRCLE, "--state", "{missing}"),
    ("solve", CIRCLE, "--t", "soon"),
    ("schema", "--bogus"),
    ("bench", "{missing}"),
    ("bench", "{yaml}", "--ticks", "2"),
    ("bench", CIRCLE, "--ticks", "2", "--sweep", "speed=1,2"),
    ("bench", CIRCLE, "--ticks", "two"),
    ("serve", "{missing}"),
    ("serve", "{yaml}"),
    ("serve", CIRCLE, "--bogus"),
    ("router", "--bogus"),
    ("sim", "--bogus"),
    ("run", "--bogus"),
    ("run", "{missing}", "--no-dashboard", "--duration", "1"),
    ("dashboard", "--bogus"),
    ("--bogus",),
    (),
]


@pytest.mark.parametrize("argv", CASES, ids=lambda a: " ".join(a) or "(none)")
def test_bad_input_exits_non_zero_without_a_traceback(argv, files) -> None:
    args = [a.format(**files) for a in argv]
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode != 0, (args, res.stdout[-500:])
    assert "Traceback" not in res.stderr, (args, res.stderr[-3000:])
    assert "Traceback" not in res.stdout, (args, res.stdout[-3000:])
    assert (res.stderr + res.stdout).strip(), args  # it says what was wrong
