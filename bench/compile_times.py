"""Cold compile times, graphmpc against acados, problem by problem, each from an empty cache.

Per problem, in this process (imports paid once, before the first):
- graphmpc's fast start (GRAPHMPC_KERNEL_OPT unset): the seconds until the solver is usable
  (symbolic build, C generation, gcc at -O0 over parallel translation units, load), and until
  its -O3 build has replaced it in the background;
- graphmpc at -O3 built synchronously (what `GRAPHMPC_KERNEL_OPT=-O3` gives);
- acados (if its wheel is installed, `make acados`): code generation and build of the same
  problem as an SQP-RTI solver (bench/acados_baseline.py's AcadosMpc, its `build_s`).

    python -m bench.compile_times [FILE ...] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from schemas.load import load_problem
from schemas.problem import Problem
from service.compiler.program import Program

DEFAULT = ["problems/circle.yaml", "problems/pendulum_on_cart.yaml", "problems/chain_mass_3.yaml"]


def _fresh_cache() -> str:
    path = tempfile.mkdtemp(prefix="graphmpc-compile-times-")
    os.environ["GRAPHMPC_CACHE_DIR"] = path
    return path


def graphmpc_fast(problem: Problem) -> tuple[float, float, int]:
    """(seconds until usable, seconds until optimised, generated library bytes at -O3)."""
    level = os.environ.pop("GRAPHMPC_KERNEL_OPT", None)  # a fast start needs it unset
    try:
        start = time.perf_counter()
        program = Program(problem)
        usable = time.perf_counter() - start
        program.library.wait()
        return usable, time.perf_counter() - start, program.library.size_bytes
    finally:
        if level is not None:
            os.environ["GRAPHMPC_KERNEL_OPT"] = level


def graphmpc_o3(problem: Problem) -> float:
    level = os.environ.get("GRAPHMPC_KERNEL_OPT")
    os.environ["GRAPHMPC_KERNEL_OPT"] = "-O3"
    try:
        start = time.perf_counter()
        Program(problem)
        return time.perf_counter() - start
    finally:
        if level is None:
            os.environ.pop("GRAPHMPC_KERNEL_OPT")
        else:
            os.environ["GRAPHMPC_KERNEL_OPT"] = level


def acados_build(problem: Problem) -> float | str:
    """acados' generation and build of the same problem (seconds), or why it cannot."""
    from bench import acados_env

    try:
        from bench.acados_baseline import AcadosMpc

        return AcadosMpc(problem).build_s
    except (acados_env.AcadosUnavailableError, ValueError) as e:
        return f"n/a ({str(e).splitlines()[0][:60]})"


def measure(path: str) -> dict:
    problem = load_problem(path)
    row: dict = {"problem": path}
    for name, fn in (("fast", graphmpc_fast), ("o3", graphmpc_o3), ("acados", acados_build)):
        cache = _fresh_cache()
        try:
            row[name] = fn(problem)
        finally:
            shutil.rmtree(cache, ignore_errors=True)
    usable, optimised, size = row.pop("fast")
    row.update(usable_s=usable, optimised_s=optimised, library_kib=size / 1024)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", default=DEFAULT)
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args()
    saved = os.environ.get("GRAPHMPC_CACHE_DIR")
    rows = []
    try:
        print(
            f"{'problem':40s} {'usable s':>9s} {'optimised s':>12s} {'-O3 s':>7s} {'acados s':>9s}"
        )
        for path in args.files:
            row = measure(path)
            rows.append(row)
            acados = row["acados"]
            acados = f"{acados:9.2f}" if isinstance(acados, float) else f" {acados}"
            print(
                f"{path:40s} {row['usable_s']:9.2f} {row['optimised_s']:12.2f} "
                f"{row['o3']:7.2f} {acados}"
            )
        print(f"load average {os.getloadavg()[0]:.1f}")
    finally:
        if saved is None:
            os.environ.pop("GRAPHMPC_CACHE_DIR", None)
        else:
            os.environ["GRAPHMPC_CACHE_DIR"] = saved
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
