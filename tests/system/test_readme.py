"""Every fenced `sh` block of README.md that is safe to run, run as a new user would: bash, from
the repository root, in a fresh shell whose PATH has no .venv (the README's own
`source .venv/bin/activate` line is what puts graphmpc and python on it).

Skipped, by design (they run until Ctrl-C or take minutes): any block with `make`, `cargo`, or a
long-running command not sent to the background (`graphmpc serve`, `graphmpc dashboard`,
`graphmpc sim`, `graphmpc run`, `python -m web.loadgen`): see LONG_RUNNING. Bounded rewrites:
`graphmpc bench --ticks N` runs at most BENCH_TICKS ticks and `--json FILE` writes into a
temporary directory, so the test leaves the tree as it was.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
LONG_RUNNING = (
    "make ",
    "cargo ",
    "CARGO_TARGET_DIR=",
    "graphmpc serve",
    "graphmpc dashboard",
    "graphmpc sim",
    "graphmpc run",
    "python -m web.loadgen",
)
BENCH_TICKS = 10

pytestmark = pytest.mark.timeout(240)


def sh_blocks(text: str) -> list[str]:
    return re.findall(r"^```(?:sh|bash)\n(.*?)^```", text, flags=re.S | re.M)


def _commands(block: str) -> list[str]:
    return [ln.split("#")[0].strip() for ln in block.splitlines() if ln.split("#")[0].strip()]


def runnable(block: str) -> bool:
    """No long-running command in the foreground."""
    for cmd in _commands(block):
        if cmd.startswith(LONG_RUNNING) and not cmd.endswith("&"):
            return False
    return True


def bounded(block: str, tmp: Path) -> str:
    block = re.sub(
        r"(graphmpc bench .*?--ticks )(\d+)",
        lambda m: m.group(1) + str(min(int(m.group(2)), BENCH_TICKS)),
        block,
    )
    return re.sub(r"--json (\S+\.json)", lambda m: f"--json {tmp / Path(m.group(1)).name}", block)


def new_user_env() -> dict[str, str]:
    venv_bin = str(ROOT / ".venv" / "bin")
    path = [p for p in os.environ.get("PATH", "").split(os.pathsep) if p and p != venv_bin]
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = os.pathsep.join(path or ["/usr/bin", "/bin"])
    return env


def _port_in_use(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


BLOCKS = sh_blocks(README.read_text())


def test_the_readme_has_the_setup_line_and_blocks_to_run() -> None:
    assert any("source .venv/bin/activate" in b for b in BLOCKS)
    assert sum(runnable(b) for b in BLOCKS) >= 2


@pytest.mark.parametrize(
    "block", [b for b in BLOCKS if runnable(b)], ids=lambda b: _commands(b)[-1][:40]
)
def test_readme_block_runs_as_written(block: str, tmp_path: Path) -> None:
    if "7447" in block and _port_in_use(7447):
        pytest.skip("tcp/127.0.0.1:7447 is taken (a `make run` or `graphmpc serve` is running)")
    script = bounded(block, tmp_path)
    if "source .venv/bin/activate" not in script:
        script = "source .venv/bin/activate\n" + script  # the README's setup line, once a shell
    res = subprocess.run(
        ["bash", "-e", "-o", "pipefail", "-c", script],
        cwd=ROOT,
        env=new_user_env(),
        capture_output=True,
        text=True,
        timeout=120,
        start_new_session=True,
    )
    assert res.returncode == 0, f"$ {script}\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr, res.stderr[-3000:]


def test_a_command_without_the_setup_line_is_what_the_issue_saw() -> None:
    """The new user's first try before the README said to activate: not found (exit 127)."""
    res = subprocess.run(
        ["bash", "-c", "graphmpc check problems/hover.yaml"],
        cwd=ROOT,
        env=new_user_env(),
        capture_output=True,
        text=True,
    )
    if res.returncode == 0:
        pytest.skip("graphmpc is installed outside .venv on this machine")
    assert res.returncode == 127


def test_the_readme_reference_examples_validate() -> None:
    """Each `reference:` line of the README's one-of-each block, in a problem whose state fits."""
    import yaml

    from schemas.problem import Problem

    text = (ROOT / "README.md").read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith("reference: {type:")]
    kinds = set()
    for line in lines:
        ref = yaml.safe_load(line.split("#")[0])["reference"]
        host = {"setpoint": "cartpole", "attitude": "attitude"}.get(ref["type"], "circle")
        data = yaml.safe_load((ROOT / f"problems/{host}.yaml").read_text())
        data["reference"] = ref
        Problem.model_validate(data)
        kinds.add(ref["type"])
    assert kinds == {"hover", "line", "circle", "figure_eight", "waypoints", "setpoint", "attitude"}
