"""A group's numeric ⊞, ⊟ and Log, compiled from its symbolic primitives.

The solver's kernels differentiate each group's `sym_retract` / `sym_local`; the numeric paths
(the plant, warm starts, the reference window, the tick's gtsam Values, the dashboard) run the
same expressions, generated once per group into a small native library by the kernel machinery
(service.compiler.kernels: cached by the hash of its C, verified before it is loaded). So the
Lie math exists once, in service/compiler/lie.py; gtsam is the reference it is tested against
(tests/unit/test_manifolds.py), never a second implementation.

A kernel's buffers are its own, so every thread gets its own kernels of the one library: the
plants of an in-process fleet step concurrently.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from service.compiler import kernels

if TYPE_CHECKING:
    from service.manifolds.base import Manifold

# columns per call of the batched paths (a serial map: one loop in C); longer inputs are cut
BATCH = 32


class GroupPaths:
    """One group's generated numeric paths on its data columns (`Manifold.to_data`)."""

    def __init__(self, man: Manifold):
        self._man = man
        self._lock = threading.Lock()
        self._library: kernels.KernelLibrary | None = None
        self._threads = threading.local()

    def functions(self) -> list[ca.Function]:
        """retract (d, δ) -> d ⊞ δ; local (a, b) -> b ⊟ a; and over BATCH columns at once,
        retracts and logs (Log(X) = X ⊟ identity, the tangent coordinates at the identity)."""
        m = self._man
        tag = m.name.lower()
        d, e = ca.SX.sym("d", m.data), ca.SX.sym("e", m.data)
        xi = ca.SX.sym("xi", m.dim)
        identity = ca.DM(m.to_data(m.identity()))
        retract = ca.Function(f"{tag}_retract", [d, xi], [m.sym_retract_data(d, xi)])
        local = ca.Function(f"{tag}_local", [d, e], [m.sym_local(m.value(d), m.value(e))])
        log = ca.Function(f"{tag}_log", [d], [m.sym_local(m.value(identity), m.value(d))])
        retracts = retract.map(f"{tag}_retracts", "serial", BATCH, [], [])
        logs = log.map(f"{tag}_logs", "serial", BATCH, [], [])
        return [retract, local, retracts, logs]

    def build(self) -> kernels.KernelLibrary:
        """The group's library, built (or loaded from the cache) on the first call. Whatever
        runs these paths in a real-time loop builds it first (Program does for its problem's
        groups): a cold build is a compiler run, at -O0 with -O3 in the background as a
        problem's kernels are (a cold -O3 build of SO3's took 220 ms of circle's compile);
        a thread's kernels made before the -O3 code is in place keep the -O0 code."""
        with self._lock:
            if self._library is None:
                self._library = kernels.build(self.functions(), fast_start=True)
            return self._library

    def _kernels(self) -> tuple[kernels.Kernel, ...]:
        """This thread's kernels (retract, local, retracts, logs) of the group's library."""
        mine = getattr(self._threads, "kernels", None)
        if mine is None:
            library = self.build()
            tag = self._man.name.lower()
            names = ("retract", "local", "retracts", "logs")
            mine = tuple(library.fresh(f"{tag}_{n}") for n in names)
            identity = self._man.to_data(self._man.identity())[:, None]
            for k in mine[2:]:  # the columns a short batch leaves unwritten: valid points
                k.inputs[0][...] = identity
            self._threads.kernels = mine
        return mine

    def retract(self, d: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """The data column of (the point of column `d`) ⊞ δ."""
        return _call(self._kernels()[0], d, delta)

    def local(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """b ⊟ a = Log(a⁻¹ b), of two data columns."""
        return _call(self._kernels()[1], a, b)

    def retracts(self, data: np.ndarray, deltas: np.ndarray) -> np.ndarray:
        """Column j of `data` (data x n) ⊞ column j of `deltas` (dim x n), every j."""
        k = self._kernels()[2]
        n = data.shape[1]
        out = np.empty((self._man.data, n))
        for s in range(0, n, BATCH):
            w = min(BATCH, n - s)
            k.inputs[0][:, :w] = data[:, s : s + w]
            k.inputs[1][:, :w] = deltas[:, s : s + w]
            k()
            out[:, s : s + w] = k.outputs[0][:, :w]
        return out

    def logs(self, data: np.ndarray) -> np.ndarray:
        """Columns (data x n) -> (n x dim): Log of each, the tangent coordinates at the
        identity, so that identity ⊞ Log(X) = X (the tick's gtsam Values in one retract)."""
        k = self._kernels()[3]
        n = data.shape[1]
        out = np.empty((n, self._man.dim))
        for s in range(0, n, BATCH):
            w = min(BATCH, n - s)
            k.inputs[0][:, :w] = data[:, s : s + w]
            k()
            out[s : s + w] = k.outputs[0][:, :w].T
        return out


def _call(k: kernels.Kernel, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """One call of a two-input, one-column kernel: its output, copied."""
    k.inputs[0][:, 0] = a
    k.inputs[1][:, 0] = b
    k()
    return k.outputs[0][:, 0].copy()
