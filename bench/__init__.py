"""Benchmarks. They time optimised kernels: importing the package fixes the kernel level to the
default -O3 where GRAPHMPC_KERNEL_OPT does not name one, so no solver here starts at -O0 and
changes speed mid-run (the service's fast start, service/compiler/kernels.py)."""

import os

os.environ.setdefault("GRAPHMPC_KERNEL_OPT", "-O3")
