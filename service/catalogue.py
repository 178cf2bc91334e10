"""The factor catalogue of a compiled problem, as the wire contract states it (`FactorInfo`).

For every named factor: its kind, step, the variables it connects, whether it is a hinge or a
hard constraint and its rows. A client in any language draws the factor graph from this list
(the dashboard does) instead of guessing structure from factor names.

Which variables a factor connects is read from the compiled family's structural Jacobian
sparsity, per factor (per row range): the row of `vcbf[ball][7]` depends on the attitude, the
position, the velocity and the thrust (eq. 22 reads the acceleration), not on the body rates.
A control name in `variables` stands for its block of u_k, the stacked control vector that is
one gtsam variable per step.
"""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING

from schemas.factors import HINGE_KINDS
from schemas.messages import FactorInfo, VariableRef
from service.graph import CompiledProblem, NamedFactor

if TYPE_CHECKING:
    from service.compiler.families import Family


def _control_blocks(compiled: CompiledProblem) -> list[tuple[str, range]]:
    """(control name, its columns of u_k), in the stacked order."""
    out, at = [], 0
    for name, c in compiled.problem.controls.items():
        out.append((name, range(at, at + c.dim)))
        at += c.dim
    return out


class _Sparsity:
    """Per family and input: the (row, column) pairs of ∂r/∂input that are structurally
    nonzero, worked out once per catalogue."""

    def __init__(self) -> None:
        self._pairs: dict[tuple[int, int], list[tuple[int, int]]] = {}

    def columns(self, fam: Family, iv: int, rows: tuple[int, int]) -> set[int]:
        """Columns of input iv that rows [start, stop) of the residual depend on."""
        pairs = self._pairs.get((id(fam), iv))
        if pairs is None:
            sp = fam.fn.jac_sparsity(0, iv)
            pairs = self._pairs[(id(fam), iv)] = list(zip(sp.row(), sp.get_col(), strict=True))
        lo, hi = rows
        return {c for r, c in pairs if lo <= r < hi}


def _family_refs(
    fam: Family, entry: NamedFactor, controls: list[tuple[str, range]], sparsity: _Sparsity
) -> list[VariableRef]:
    lo = entry.rows.start - entry.block.start  # its rows within the family's block
    rows = (lo, lo + (entry.rows.stop - entry.rows.start))
    refs: list[VariableRef] = []
    for iv, v in enumerate(fam.variables):
        cols = sparsity.columns(fam, iv, rows)
        if not cols:
            continue
        if v.component is None:
            refs += [
                VariableRef(component=n, step=entry.step) for n, r in controls if cols & set(r)
            ]
        else:
            refs.append(VariableRef(component=v.component, step=entry.step + v.offset))
    if not refs:  # a constant residual: gtsam still hangs it on a variable, the family's first
        v = fam.variables[0]
        names = [n for n, _ in controls] if v.component is None else [v.component]
        refs = [VariableRef(component=n, step=entry.step + v.offset) for n in names]
    return refs


def _entry(
    compiled: CompiledProblem,
    entry: NamedFactor,
    controls: list[tuple[str, range]],
    sparsity: _Sparsity,
) -> FactorInfo:
    if entry.family is None:  # gtsam's own C++ factor: the control rate ties u_{k-1}, u_k
        refs = [
            VariableRef(component=n, step=s)
            for s in (entry.step - 1, entry.step)
            for n, _ in controls
        ]
        m = sum(len(r) for _, r in controls)
        return FactorInfo(
            name=entry.name,
            kind=entry.kind,
            group=entry.kind,
            step=entry.step,
            variables=refs,
            hinge=entry.kind in HINGE_KINDS,
            hard=bool(getattr(entry, "hard", False)),
            rows=(0, m),
        )
    fam = compiled.program.families[entry.family]
    lo = entry.rows.start - entry.block.start
    template = next((t for t, r in fam.names if r.start == lo), entry.name)
    return FactorInfo(
        name=entry.name,
        kind=entry.kind,
        group=template.replace("[{k}]", ""),
        step=entry.step,
        variables=_family_refs(fam, entry, controls, sparsity),
        hinge=bool(fam.hinge),  # an equality, hard or not, is no hinge
        # engineer A's issue 10 adds `hard` to families and entries; absent, it is soft
        hard=bool(getattr(entry, "hard", getattr(fam, "hard", False))),
        rows=(entry.rows.start, entry.rows.stop),
    )


def catalogue(compiled: CompiledProblem) -> list[FactorInfo]:
    """Every named factor of the compiled graph, in the graph's order (the order of
    `Solution.residuals`). A name reported over several graph factors is one entry whose
    variables are the union of theirs."""
    controls, sparsity = _control_blocks(compiled), _Sparsity()
    out: dict[str, FactorInfo] = {}
    for entry in compiled.catalogue:
        info = _entry(compiled, entry, controls, sparsity)
        seen = out.get(info.name)
        if seen is None:
            out[info.name] = info
            continue
        refs = seen.variables + [v for v in info.variables if v not in seen.variables]
        out[info.name] = seen.model_copy(update={"variables": refs, "hard": seen.hard or info.hard})
    return list(out.values())


def catalogue_id(yaml_text: str, entries: list[FactorInfo]) -> str:
    """A short hash of the problem in force: its YAML and its catalogue. It changes on every
    swap that changes anything a client reads from ProblemInfo (an obstacle moved in the YAML
    changes the scene even when the graph stays the same), and only then."""
    body = json.dumps(
        {"yaml": yaml_text, "catalogue": [e.model_dump(mode="json") for e in entries]},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(body.encode()).hexdigest()[:16]
