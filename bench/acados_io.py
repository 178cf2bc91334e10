"""Per-tick calls into a generated acados solver without acados_template's per-call overhead.

AcadosOcpSolver.set/get (acados 0.2, ctypes) re-declare argtypes and query the dimension through
one more C call on every call: ~20 µs each, and a tick makes ~4 N + 4 of them, which on N = 20
measured more than the QP itself. This binds the same C entry points once (acados_c's
ocp_nlp_out_set / ocp_nlp_out_get / ocp_nlp_constraints_model_set / ocp_nlp_get and the
generated `<name>_acados_update_params` / `<name>_acados_solve`) and passes numpy buffers
directly; dimensions are checked once here, from the OCP, not on every call.
"""

from __future__ import annotations

import os
import sys
from ctypes import c_char_p, c_int, c_void_p

import numpy as np

_FIELDS = {f: f.encode() for f in ("x", "u", "lbx", "ubx", "time_tot", "sqp_iter")}


class SolverIO:
    def __init__(self, solver, nx: int, nu: int, np_: int, quiet: bool = False):
        lib, name = solver.shared_lib, solver.model_name
        self.N, self.nx, self.nu, self.np = solver.N, nx, nu, np_
        self._cfg, self._dims = solver.nlp_config, solver.nlp_dims
        self._out, self._in, self._solver = solver.nlp_out, solver.nlp_in, solver.nlp_solver
        self._capsule = solver.capsule
        six = [c_void_p, c_void_p, c_void_p, c_int, c_char_p, c_void_p]
        self._out_set, self._out_get = lib.ocp_nlp_out_set, lib.ocp_nlp_out_get
        self._con_set = lib.ocp_nlp_constraints_model_set
        for f in (self._out_set, self._out_get, self._con_set):
            f.argtypes, f.restype = six, None
        self._get = lib.ocp_nlp_get
        self._get.argtypes, self._get.restype = [c_void_p, c_void_p, c_char_p, c_void_p], None
        self._params = getattr(lib, f"{name}_acados_update_params")
        self._params.argtypes, self._params.restype = [c_void_p, c_int, c_void_p, c_int], c_int
        self._solve = getattr(lib, f"{name}_acados_solve")
        self._solve.argtypes, self._solve.restype = [c_void_p], c_int
        self._reset = getattr(lib, f"{name}_acados_reset", None)
        # acados printf()s "maximum iterations reached" and QP errors whatever print_level
        # says: `quiet` points fd 1 at /dev/null around the call (two dup2s, ~µs); the return
        # code says the same
        self._quiet = (os.dup(1), os.open(os.devnull, os.O_WRONLY)) if quiet else None
        self._double = np.zeros(1)
        self._int = np.zeros(1, dtype=np.int64)
        self._double_p, self._int_p = self._double.ctypes.data, self._int.ctypes.data

    def set_parameters(self, P: np.ndarray) -> None:
        """P: (N + 1) x np, stage k's parameters in row k."""
        P = np.ascontiguousarray(P, dtype=float)
        assert P.shape == (self.N + 1, self.np)
        base, row = P.ctypes.data, 8 * self.np  # row k's address: .ctypes per row costs ~5 µs
        for k in range(self.N + 1):
            self._params(self._capsule, k, base + k * row, self.np)

    def set_guess(self, X: np.ndarray, U: np.ndarray) -> None:
        """X: (N + 1) x nx, U: N x nu, the iterate the solve starts from."""
        X = np.ascontiguousarray(X, dtype=float)
        U = np.ascontiguousarray(U, dtype=float)
        assert X.shape == (self.N + 1, self.nx) and U.shape == (self.N, self.nu)
        a = (self._cfg, self._dims, self._out)
        xs, us = X.ctypes.data, U.ctypes.data
        fx, fu, rx, ru = _FIELDS["x"], _FIELDS["u"], 8 * self.nx, 8 * self.nu
        for k in range(self.N + 1):
            self._out_set(*a, k, fx, xs + k * rx)
            if k < self.N:
                self._out_set(*a, k, fu, us + k * ru)

    def set_initial_state(self, x0: np.ndarray) -> None:
        x0 = np.ascontiguousarray(x0, dtype=float)
        assert x0.shape == (self.nx,)
        a = (self._cfg, self._dims, self._in)
        self._con_set(*a, 0, _FIELDS["lbx"], x0.ctypes.data)
        self._con_set(*a, 0, _FIELDS["ubx"], x0.ctypes.data)

    def solve(self) -> int:
        if self._quiet is None:
            return int(self._solve(self._capsule))
        sys.stdout.flush()
        os.dup2(self._quiet[1], 1)
        try:
            return int(self._solve(self._capsule))
        finally:
            os.dup2(self._quiet[0], 1)

    def solution(self) -> tuple[np.ndarray, np.ndarray]:
        """(X: (N + 1) x nx, U: N x nu) of the last solve."""
        X, U = np.empty((self.N + 1, self.nx)), np.empty((self.N, self.nu))
        a = (self._cfg, self._dims, self._out)
        xs, us = X.ctypes.data, U.ctypes.data
        fx, fu, rx, ru = _FIELDS["x"], _FIELDS["u"], 8 * self.nx, 8 * self.nu
        for k in range(self.N + 1):
            self._out_get(*a, k, fx, xs + k * rx)
            if k < self.N:
                self._out_get(*a, k, fu, us + k * ru)
        return X, U

    def time_tot_ms(self) -> float:
        self._get(self._cfg, self._solver, _FIELDS["time_tot"], self._double_p)
        return float(self._double[0]) * 1000.0

    def reset(self) -> None:
        """Forget the iterate and the QP solver's memory (after a failed solve)."""
        if self._reset is not None:
            self._reset.argtypes, self._reset.restype = [c_void_p, c_int], c_int
            self._reset(self._capsule, 1)

    def iterations(self) -> int:
        self._int[0] = 0
        self._get(self._cfg, self._solver, _FIELDS["sqp_iter"], self._int_p)
        return int(self._int[0])
