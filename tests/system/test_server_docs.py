"""The Python examples in docs/zenoh.md run as written against a live service."""

from __future__ import annotations

import re

import pytest

from tests.system.zenoh_helpers import CIRCLE, ROOT, endpoint, free_port, serve

pytestmark = pytest.mark.timeout(120)

DOC = (ROOT / "docs" / "zenoh.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", DOC, flags=re.S)
RUNNABLE = [b for b in BLOCKS if "zenoh.open" in b or "Client(" in b]


def test_doc_has_examples():
    assert len(RUNNABLE) >= 2


@pytest.mark.parametrize("index", range(len(RUNNABLE)))
def test_example_runs(index, capsys):
    p = free_port()
    code = RUNNABLE[index].replace("tcp/127.0.0.1:7447", endpoint(p))
    with serve(str(CIRCLE), "--listen", endpoint(p), "--log", "warning"):
        exec(compile(code, f"docs/zenoh.md example {index}", "exec"), {})
    out = capsys.readouterr().out
    assert "error:" not in out and "rejected:" not in out, out
    if "swap_problem" in code:
        assert "invalid_problem factors[6].alpha" in out, out
        assert "['circle']" in out, out
    else:
        assert re.search(r"\[[-0-9.e]+, [-0-9.e]+, [-0-9.e]+\]", out), out  # omega of u_0
