"""One served problem: its solver behind a lock, pending obstacle updates, and hot swap.

No Zenoh here: `service.server` wires an Instance to key expressions, and the MAVSDK bridge and
tests call it directly. A compiled graph (and its warm start) is one mutable object, so each
solver has a lock held for a whole solve; which solver is in force is guarded by a short lock of
its own, so a swap never waits behind a running solve (that solve finishes on the old graph).

A vehicle's instance is its own: once a bridge `claim()`s it, solve queries from the network are
answered by a second solver compiled from the same problem (the bridge's warm start never moves)
and state puts from the network are refused (`owned_by_bridge`).
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from pydantic import BaseModel

from schemas.load import ProblemError, parse_problem
from schemas.messages import (
    NeighbourReport,
    ObstacleUpdate,
    Plan,
    ProblemInfo,
    Solution,
    SolveReply,
    SolveRequest,
)
from schemas.problem import Problem
from service.catalogue import catalogue, catalogue_id
from service.errors import InputError
from service.fleet.slots import neighbourhood_for, write_slots
from service.lint import path_samples, safety_radii
from service.server.codec import construct
from service.server.limits import Limits
from service.server.precompile import precompile

log = logging.getLogger("graphmpc.server")

Publish = Callable[[str, BaseModel], None]


def _compile(problem: Problem):  # -> service.solver.Solver
    from service.solver import Solver  # gtsam: imported when a problem is first compiled

    try:
        return Solver(problem)
    except (ValueError, TypeError, KeyError, RuntimeError) as e:
        # gtsam and the compiler report what they cannot build; it is the YAML's fault.
        raise ProblemError("problem", [f"cannot compile: {e}"]) from None


_INLINE_CHECK_CHARS = 8192  # swaps up to this size are validated here before the child starts
_SLICE_S = 0.0005  # GIL hand-over interval while a swap compiles here (Python's default: 5 ms)
_slices_lock = threading.Lock()
_slices_users = 0
_slices_default = sys.getswitchinterval()


@contextmanager
def _short_gil_slices() -> Iterator[None]:
    """While a swap's compile holds the GIL in this process, hand it over every 0.5 ms.

    A solve thread waiting for the GIL gets it after one switch interval; at the default 5 ms a
    compile running beside a 4 ms solve would make it ~10 ms. The interval is process-wide, so
    it is shortened only for the compile, and restored when the last concurrent swap is done.
    """
    global _slices_users, _slices_default
    with _slices_lock:
        if _slices_users == 0:
            _slices_default = sys.getswitchinterval()
            sys.setswitchinterval(_SLICE_S)
        _slices_users += 1
    try:
        yield
    finally:
        with _slices_lock:
            _slices_users -= 1
            if _slices_users == 0:
                sys.setswitchinterval(_slices_default)


@dataclass(eq=False)
class _Slot:
    """One compiled solver, the lock held for each of its solves, and its pending updates."""

    solver: object  # service.solver.Solver
    lock: threading.Lock = field(default_factory=threading.Lock)
    pending: dict[str, ObstacleUpdate] = field(default_factory=dict)


def reply_from(solution: Solution, instance: str, cls: type[SolveReply] = SolveReply, **extra):
    """Solution -> SolveReply/Plan without re-validating what the solver already built."""
    # a Solution's __dict__ holds its fields in order (constructed or validated): with the
    # instance it is a SolveReply's, which construct takes as it is (a Plan's: and seq); its
    # private attributes go along (what Solver.expand builds the full detail from)
    return construct(
        cls, {**solution.__dict__, "instance": instance, **extra}, solution.__pydantic_private__
    )


class Instance:
    """A problem served under one instance name.

    `solve` and `swap` are safe from any thread. `publish` is set by the Service once its Zenoh
    session is open (the MAVSDK bridge publishes setpoints and status through it).
    """

    def __init__(self, name: str, problem: Problem, yaml_text: str, limits: Limits | None = None):
        self.name = name
        self.limits = limits or Limits()
        self._slot_lock = threading.Lock()  # short: which solver is in force (swap vs solve)
        self._obstacle_lock = threading.Lock()  # short: put handlers must never wait on a solve
        self._swap_lock = threading.Lock()  # one swap at a time
        self._running: dict[int, float] = {}  # thread id -> start of its solve (monotonic)
        self._publish: Publish | None = None
        self.owner: str | None = None
        self.refused_states = 0  # network state puts refused while owned (owned_by_bridge)
        self._external: _Slot | None = None  # the network's solver once a bridge owns this
        self._listener = None  # service.fleet.listener.NeighbourListener, once listening
        self._session = None  # the Service's Zenoh session, once started (for the listener)
        # The problem from the command line is trusted (no limits), but solves under a deadline.
        solver = _compile(self.limits.with_deadline(problem))
        self._main = _Slot(solver)
        self._install(problem, yaml_text, solver)

    # -------------------------------------------------------------------------------- state

    def _install(
        self, problem: Problem, yaml_text: str, solver, info: ProblemInfo | None = None
    ) -> None:
        info = info or self._describe(problem, yaml_text, solver)
        solver.catalogue_id = info.catalogue_id
        self._problem, self._yaml, self._solver = problem, yaml_text, solver
        self._obstacle_names = {o.name for o in problem.obstacles}
        self._info = info
        # the plans of the vehicles it avoids (docs/fleet.md); a swap starts a new one
        self.neighbours = neighbourhood_for(self.name, problem)

    def _describe(self, problem: Problem, yaml_text: str, solver) -> ProblemInfo:
        """The ProblemInfo of a compiled problem (built before the install's short lock)."""
        entries = catalogue(solver.compiled)  # what each named factor connects (the dashboard)
        return ProblemInfo(
            instance=self.name,
            name=problem.name,
            yaml=yaml_text,
            state=dict(problem.state),
            controls={k: c.dim for k, c in problem.controls.items()},
            steps=problem.horizon.steps,
            dt=problem.horizon.dt,
            factors=list(solver.factor_names),
            catalogue=entries,
            catalogue_id=catalogue_id(yaml_text, entries),
            path=path_samples(problem),
            safety_radii=safety_radii(problem),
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

    def plan(self, reply: SolveReply, seq: int = 0) -> Plan:
        """A reply as the Plan to publish. Its catalogue_id is the reply's own, the one of the
        solver that computed it: a swap between the solve and this call must not relabel it."""
        return reply_from(reply, self.name, cls=Plan, seq=seq)

    # -------------------------------------------------------------------------------- solve

    def solve(self, request: SolveRequest) -> SolveReply:
        """One solve of the solver in force; InputError for a request the problem rejects.

        A numerically failed solve is not an error: it returns its failure status. This is the
        owner's solve (the bridge's, or everyone's while nobody has claimed the instance).
        """
        with self._slot_lock:
            slot = self._main
        return self._solve(slot, request)

    def solve_external(self, request: SolveRequest) -> SolveReply:
        """A solve asked over the network: the owner's solver unless a bridge has claimed it."""
        with self._slot_lock:
            slot = self._external or self._main
        return self._solve(slot, request)

    def _solve(self, slot: _Slot, request: SolveRequest) -> SolveReply:
        solver = slot.solver
        overrides = request.obstacles or []
        if len(overrides) > len(solver.problem.obstacles):
            # before the lock: the names (unique, SolveRequest checks) cannot all be known
            raise InputError(
                "invalid_request",
                f"{len(overrides)} obstacle overrides; the problem has "
                f"{len(solver.problem.obstacles)} obstacles",
                "obstacles",
            )
        with slot.lock:
            if slot.pending:  # read unlocked: an update that races it is the next solve's
                with self._obstacle_lock:
                    pending, slot.pending = list(slot.pending.values()), {}
                solver.set_obstacles(pending)
            self._write_neighbours(solver, request.t, request.state)
            me = threading.get_ident()
            self._running[me] = time.monotonic()
            try:
                solution = solver.solve(
                    request.state,
                    request.t,
                    obstacles=request.obstacles,
                    reference=request.reference,
                    detail=request.detail,
                )
            except InputError:
                raise
            except Exception:
                # The solver promises not to raise for numerical trouble; if it does anyway, its
                # warm start is suspect, and shifting it into every later solve would repeat the
                # failure. Start the next solve cold.
                solver.reset()
                raise
            finally:
                self._running.pop(me, None)
        return reply_from(solution, self.name)

    def prepare(self, t: float) -> bool:
        """Prepare the owner's next solve at time t (`Solver.prepare`, real-time iteration):
        called between ticks, after a reply, so the solve at t only adds the measured state.

        Same discipline as `solve`: the solver in force, under its lock (a swap meanwhile
        leaves the new solver unprepared; its first solve is a plain one). False when nothing
        was prepared: see Solver.prepare, or obstacle updates are pending (the solve applies
        them, and reports a bad one, as it always has). A failure forgets the warm start, as a
        failed solve does, and is False too: a preparation is never the reason a tick fails.
        """
        with self._slot_lock:
            slot = self._main
        solver = slot.solver
        with slot.lock:
            with self._obstacle_lock:
                if slot.pending:
                    return False
            me = threading.get_ident()
            self._running[me] = time.monotonic()
            try:
                self._write_neighbours(solver, t, None)
                return bool(solver.prepare(t))
            except Exception:  # noqa: BLE001 - see the docstring
                log.exception("instance %s: prepare(%.3f) failed; next solve is cold", self.name, t)
                solver.reset()
                return False
            finally:
                self._running.pop(me, None)

    def _write_neighbours(self, solver, t: float, state) -> None:  # noqa: ANN001
        hood = self.neighbours
        # a solve still running on a swapped-out problem keeps its own slots
        if hood is not None and solver.problem.neighbours is hood.spec:
            write_slots(solver, hood, t, state)

    def neighbour_report(self) -> NeighbourReport:
        """Whom this instance hears and what became of their plans (the `neighbours` query);
        `listening` False for a problem without `neighbours:`."""
        hood = self.neighbours
        if hood is None:
            return NeighbourReport(instance=self.name, listening=False, t=None)
        return hood.report(self.name)

    def listen_neighbours(self, session) -> None:  # noqa: ANN001 - a zenoh.Session
        """Hear the plans of the neighbours the problem declares, now or after a swap (the
        Service calls it once started)."""
        from service.fleet.listener import NeighbourListener

        self._session = session
        if self._listener is None and self.neighbours is not None:
            self._listener = NeighbourListener(session, lambda: self.neighbours).start()

    def stop_neighbours(self) -> None:
        self._session = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def stalled_s(self) -> float:
        """How long the longest running solve has run (0 when none runs)."""
        starts = list(self._running.values())
        return time.monotonic() - min(starts) if starts else 0.0

    def reset(self) -> None:
        """Forget the warm start (the next solve starts cold, as on a fresh instance)."""
        with self._slot_lock:
            slot = self._main
        with slot.lock:
            slot.solver.reset()

    # ---------------------------------------------------------------------------- ownership

    def claim(self, owner: str = "bridge") -> Callable[[SolveRequest], SolveReply]:
        """Make the instance the owner's: returns the owner's solve (`prepare` is its
        preparation phase, for the owner to call between its solves).

        From now on network solves use a solver of their own (compiled here, before the owner's
        first tick) and network state puts are refused with `owned_by_bridge`.
        """
        if self.owner is not None and self.owner != owner:
            raise RuntimeError(f"instance {self.name} is already owned by {self.owner}")
        with self._swap_lock:  # a swap in progress installs both solvers, or neither
            external = _Slot(_compile(self.limits.with_deadline(self._problem)))
            external.solver.catalogue_id = self._info.catalogue_id
            with self._slot_lock:
                self.owner, self._external = owner, external
        log.info("instance %s: owned by %s (network solves use their own solver)", self.name, owner)
        return self.solve

    def check_state_put(self) -> None:
        """InputError owned_by_bridge when a state put from the network must be refused."""
        if self.owner is not None:
            self.refused_states += 1
            if self.refused_states in (1, 10, 100) or self.refused_states % 1000 == 0:
                log.warning(
                    "instance %s: refused a state put from the network (owned by %s; %d so far)",
                    self.name,
                    self.owner,
                    self.refused_states,
                )
            raise InputError(
                "owned_by_bridge",
                f"instance {self.name} is flown by its {self.owner}: its state comes from the "
                "vehicle; query solve for a plan of your own",
                "state",
            )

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
            for slot in (self._main, self._external):
                if slot is not None:
                    for u in updates:
                        slot.pending[u.name] = u

    # --------------------------------------------------------------------------------- swap

    def swap(self, yaml_text: str) -> ProblemInfo:
        """Check, validate and compile a new problem, then swap it in atomically.

        InputError limit_exceeded/compile_timeout, or ProblemError (field-path lines); either way
        the old problem stays in force. In order, each step bounded by the ones before it: the
        YAML's size; for a problem-sized text (8 kB) the raw counts (service/server/limits.py),
        pydantic and the cost figures here; then in a child process (time and memory limits,
        lowest CPU priority) the same checks and a test compile that leaves the native kernel in
        the cache; then here the compile, a cache hit. Solves go on meanwhile; the install takes
        only the short slot lock.
        """
        with self._swap_lock:
            limits = self.limits
            t0 = time.monotonic()
            limits.check_swap_size(yaml_text)  # bounds everything that follows
            problem = None
            if len(yaml_text) <= _INLINE_CHECK_CHARS:
                # a problem-sized file: refused here in milliseconds if it is bad (the child's
                # start costs ~0.3 s); anything bigger is parsed in the child first
                with _short_gil_slices():
                    limits.check_yaml(yaml_text)
                    problem = parse_problem(yaml_text, source="problem")
                    limits.check_problem(problem)
            report = precompile(yaml_text, limits)
            with _short_gil_slices():
                if problem is None:  # the child accepted it: a problem within every limit
                    problem = parse_problem(yaml_text, source="problem")
                    limits.check_problem(problem)
                deadlined = limits.with_deadline(problem)
                main = _Slot(_compile(deadlined))
                external = _Slot(_compile(deadlined)) if self.owner is not None else None
                info = self._describe(problem, yaml_text, main.solver)
                for slot in (main, external):
                    if slot is not None:  # labelled before any solve can reach them
                        slot.solver.catalogue_id = info.catalogue_id
            with self._slot_lock, self._obstacle_lock:
                # pending updates named the old problem's obstacles: the new slots start empty
                self._main, self._external = main, external
                self._install(problem, yaml_text, main.solver, info)
            if self._session is not None:  # a problem with neighbours: hear them from now on
                self.listen_neighbours(self._session)
        log.info(
            "instance %s: problem swapped to %s in %.2f s (test compile %.2f s)",
            self.name,
            problem.name,
            time.monotonic() - t0,
            report.get("wall_s", 0.0),
        )
        return self._info

    # ------------------------------------------------------------------------------ publish

    def publish(self, suffix: str, msg: BaseModel) -> None:
        """Put msg as JSON on graphmpc/@v1/<instance>/<suffix>.

        A Plan from outside the service (the MAVSDK bridge publishes the plan it flies) carries
        the catalogue_id its solver gave it; it is never filled in from the problem in force at
        publish time, which may be a newer one than the plan's (issue 23, D1).
        """
        if self._publish is None:
            raise RuntimeError(f"instance {self.name}: the service is not started")
        self._publish(suffix, msg)
