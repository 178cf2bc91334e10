"""One served problem: its solver behind a lock, pending obstacle updates, and hot swap.

No Zenoh here: `service.server` wires an Instance to key expressions, and the MAVSDK bridge and
tests call it directly. One lock per instance serialises solves because a compiled graph (and its
warm start) is one mutable object; different instances have different locks.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from pydantic import BaseModel

from schemas.load import ProblemError, parse_problem
from schemas.messages import (
    ObstacleUpdate,
    ProblemInfo,
    Solution,
    SolveReply,
    SolveRequest,
)
from schemas.problem import Problem
from service.errors import InputError

log = logging.getLogger("graphmpc.server")

Publish = Callable[[str, BaseModel], None]
_SOLUTION_FIELDS = tuple(Solution.model_fields)


def _compile(problem: Problem):  # -> service.solver.Solver
    from service.solver import Solver  # gtsam: imported when a problem is first compiled

    return Solver(problem)


def reply_from(solution: Solution, instance: str, cls: type[SolveReply] = SolveReply, **extra):
    """Solution -> SolveReply/Plan without re-validating what the solver already built."""
    fields = {k: getattr(solution, k) for k in _SOLUTION_FIELDS}
    return cls.model_construct(**fields, instance=instance, **extra)


class Instance:
    """A problem served under one instance name.

    `solve` and `swap` are safe from any thread. `publish` is set by the Service once its Zenoh
    session is open (the MAVSDK bridge publishes setpoints and status through it).
    """

    def __init__(self, name: str, problem: Problem, yaml_text: str):
        self.name = name
        self._lock = threading.Lock()  # held for a whole solve; also guards the swap
        self._obstacle_lock = threading.Lock()  # short: put handlers must never wait on a solve
        self._pending: dict[str, ObstacleUpdate] = {}
        self._publish: Publish | None = None
        self._install(problem, yaml_text, _compile(problem))

    # -------------------------------------------------------------------------------- state

    def _install(self, problem: Problem, yaml_text: str, solver) -> None:
        self._problem, self._yaml, self._solver = problem, yaml_text, solver
        self._obstacle_names = {o.name for o in problem.obstacles}
        self._info = ProblemInfo(
            instance=self.name,
            name=problem.name,
            yaml=yaml_text,
            state=dict(problem.state),
            controls={k: c.dim for k, c in problem.controls.items()},
            steps=problem.horizon.steps,
            dt=problem.horizon.dt,
            factors=list(solver.factor_names),
        )

    @property
    def problem(self) -> Problem:
        return self._problem

    @property
    def yaml(self) -> str:
        return self._yaml

    @property
    def solver(self):  # -> service.solver.Solver; for in-process inspection only
        return self._solver

    def info(self) -> ProblemInfo:
        return self._info

    # -------------------------------------------------------------------------------- solve

    def solve(self, request: SolveRequest) -> SolveReply:
        """One solve under the instance lock; InputError for a request the problem rejects.

        A numerically failed solve is not an error: it returns its failure status.
        """
        with self._lock:
            solver = self._solver
            with self._obstacle_lock:
                pending, self._pending = list(self._pending.values()), {}
            if pending:
                solver.set_obstacles(pending)
            try:
                solution = solver.solve(
                    request.state,
                    request.t,
                    obstacles=request.obstacles,
                    reference=request.reference,
                )
            except InputError:
                raise
            except Exception:
                # The solver promises not to raise for numerical trouble; if it does anyway, its
                # warm start is suspect, and shifting it into every later solve would repeat the
                # failure. Start the next solve cold.
                solver.reset()
                raise
        return reply_from(solution, self.name)

    def reset(self) -> None:
        """Forget the warm start (the next solve starts cold, as on a fresh instance)."""
        with self._lock:
            self._solver.reset()

    def queue_obstacles(self, updates: list[ObstacleUpdate]) -> None:
        """Remember obstacle updates for the next solve (newest per name wins).

        Names are checked now, so the sender of a bad update hears about it at once rather than
        the next solve failing.
        """
        for i, u in enumerate(updates):
            if u.name not in self._obstacle_names:
                known = ", ".join(sorted(self._obstacle_names)) or "none"
                raise InputError(
                    "unknown_obstacle",
                    f"unknown obstacle {u.name!r} (problem has: {known})",
                    f"obstacles[{i}].name",
                )
        with self._obstacle_lock:
            for u in updates:
                self._pending[u.name] = u

    # --------------------------------------------------------------------------------- swap

    def swap(self, yaml_text: str) -> ProblemInfo:
        """Validate and compile a new problem, then swap it in atomically.

        ProblemError (field-path lines) if it does not validate or compile; the old problem stays
        in force. Compiling happens outside the lock so solves continue meanwhile.
        """
        problem = parse_problem(yaml_text, source="problem")
        try:
            solver = _compile(problem)
        except (ValueError, TypeError, KeyError, RuntimeError) as e:
            # gtsam and the compiler report what they cannot build; it is the YAML's fault.
            raise ProblemError("problem", [f"cannot compile: {e}"]) from None
        with self._lock:
            with self._obstacle_lock:
                self._pending = {}  # updates named the old problem's obstacles
                self._install(problem, yaml_text, solver)
        log.info("instance %s: problem swapped to %s", self.name, problem.name)
        return self._info

    # ------------------------------------------------------------------------------ publish

    def publish(self, suffix: str, msg: BaseModel) -> None:
        """Put msg as JSON on graphmpc/@v1/<instance>/<suffix>."""
        if self._publish is None:
            raise RuntimeError(f"instance {self.name}: the service is not started")
        self._publish(suffix, msg)
