"""A family's runtime parameters at one step, laid out by name (acados' AcadosParamManager in
spirit): each slot is added once, with its size or the symbol the family's expression already
reads, and the parameter vector is the slots in the order they were added. The compiler builds
expressions from the slots' symbols; every writer (the solver's per-tick data in
service/parameters.py, the hard factors' multipliers, the IPOPT baseline, tests) reads a slot's
rows by name, so no offset is computed in two places.

Slot names: "t"; "target.<component>"; "u_ref"; "obstacle.<name>.centre|velocity|safe";
"neighbour.<i>.centre|velocity|safe|on"; "context.t|position|velocity|yaw"; "al.mu", "al.scale"
(a hard family's, after its others).
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class ParamLayout:
    def __init__(self) -> None:
        self._slots: dict[str, slice] = {}
        self._pieces: list[ca.SX] = []
        self.size = 0

    def add(self, name: str, what: int | ca.SX) -> ca.SX:
        """A slot of `what` rows (a new symbol), or holding the column symbol `what`; returns
        the slot's symbol."""
        if name in self._slots:
            raise ValueError(f"parameter slot {name!r} added twice")
        sym = ca.SX.sym(name.replace(".", "_"), what) if isinstance(what, int) else what
        n = sym.shape[0]
        self._slots[name] = slice(self.size, self.size + n)
        self._pieces.append(sym)
        self.size += n
        return sym

    def like(self) -> ParamLayout:
        """The same slots over new symbols (a function that calls another family's with
        parameters of that family's layout)."""
        out = ParamLayout()
        for name, rows in self._slots.items():
            out.add(name, rows.stop - rows.start)
        return out

    def vector(self) -> ca.SX:
        """The parameter vector: every slot's symbol, in order."""
        return ca.vertcat(*self._pieces) if self._pieces else ca.SX(0, 1)

    def __getitem__(self, name: str) -> slice:
        return self._slots[name]

    def __contains__(self, name: str) -> bool:
        return name in self._slots

    def names(self) -> list[str]:
        return list(self._slots)

    def pack(self, values: dict[str, object]) -> np.ndarray:
        """One step's parameter vector from slot values by name (slots left out are zero)."""
        out = np.zeros(self.size)
        for name, value in values.items():
            out[self._slots[name]] = value
        return out
