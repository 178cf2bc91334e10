"""What one request may cost the service, checked before the work starts.

A problem swap is the expensive request: it compiles a graph whose size the YAML chooses. Each
limit below bounds one way of asking for unbounded work, and a request over one is refused with
ErrorReply `limit_exceeded` (path: the field, message: the figure and the limit) while the old
problem keeps serving. The cheap counts run on the raw YAML before pydantic, so 100,000 obstacles
are refused without validating one of them. docs/security.md lists the limits and their defaults;
`graphmpc serve --limits FILE` (a YAML or JSON Limits object) changes them.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from schemas import manifolds
from schemas.problem import Problem
from service.errors import InputError

_TOKEN = re.compile(r"[A-Za-z_]\w*|\d+\.?\d*(?:[eE][-+]?\d+)?|\*\*|[-+*/^()\[\],<>=]")
_NOT_EXPRESSIONS = frozenset({"description", "name"})  # free text, not expression source
_MAX_WALK_DEPTH = 64
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml when installed: 10x faster


class Limits(BaseModel):
    """Per-request limits of a service (every instance). Defaults fit every shipped problem
    with room to spare (circle.yaml: 180 horizon states, 520 iteration cost)."""

    model_config = ConfigDict(extra="forbid")

    max_payload_bytes: int = Field(1 << 20, ge=1024, description="any query or put payload")
    max_swap_bytes: int = Field(
        64 << 10,
        ge=1024,
        description="a swap's YAML text (the largest shipped problem is 1.8 kB): parsing YAML "
        "costs about 6 us per byte, so this bounds the parse before anything parses it",
    )
    max_horizon_states: int = Field(
        2000, ge=1, description="horizon.steps x the state's tangent dimension"
    )
    max_obstacles: int = Field(64, ge=0, description="obstacles in a problem")
    max_geofence_planes: int = Field(64, ge=0, description="half-spaces (a box counts 2 per axis)")
    max_factors: int = Field(32, ge=1, description="entries of the problem's factors list")
    max_graph_factors: int = Field(
        20000, ge=1, description="named factors of the compiled graph (steps x kinds x obstacles)"
    )
    max_iteration_cost: int = Field(
        60000,
        ge=1,
        description="iterations per solve (realtime: iterations; converge: max_iterations) x "
        "horizon.steps x (state dimension + control dimension)",
    )
    max_expression_tokens: int = Field(
        5000, ge=1, description="tokens (names, numbers, operators) of all the problem's strings"
    )
    compile_timeout_s: float = Field(
        30.0, gt=0.0, description="validating and compiling a swap (native kernel build included)"
    )
    compile_memory_mb: int = Field(
        2048, ge=64, description="address space of the process that test-compiles a swap (MB)"
    )
    deadline_ticks: float = Field(
        4.0,
        gt=0.0,
        description="a solve's deadline when the problem sets none: this many ticks "
        "(1/solver.rate_hz, default horizon.dt); the best iterate so far comes back with status "
        "deadline",
    )
    max_deadline_ms: float = Field(
        1000.0, gt=0.0, description="cap on any solve's deadline, the problem's own included"
    )
    unresponsive_s: float = Field(
        2.0,
        gt=0.0,
        description="the alive token is withdrawn while one solve has run this long, and "
        "declared again when it returns",
    )

    @classmethod
    def load(cls, path: str | Path) -> Limits:
        """From a YAML/JSON file; ValueError naming the file and field."""
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
            return cls.model_validate(data)
        except OSError as e:
            raise ValueError(f"{path}: cannot read: {e.strerror}") from None
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: YAML syntax error: {e}") from None
        except ValidationError as e:
            first = e.errors(include_url=False)[0]
            where = ".".join(str(x) for x in first["loc"]) or "<root>"
            raise ValueError(f"{path}: {where}: {first['msg']}") from None

    # ---------------------------------------------------------------------------- checks

    def check_payload(self, size: int) -> None:
        if size > self.max_payload_bytes:
            _refuse("payload", f"{size} bytes", self.max_payload_bytes, "max_payload_bytes")

    def check_swap_size(self, text: str) -> None:
        size = len(text.encode("utf-8", "surrogatepass"))
        if size > self.max_swap_bytes:
            _refuse("yaml", f"{size} bytes of YAML", self.max_swap_bytes, "max_swap_bytes")

    def check_yaml(self, text: str) -> None:
        """The counts that need no validation, on the raw YAML (before pydantic)."""
        self.check_swap_size(text)
        try:
            data = yaml.load(text, Loader=_Loader)  # noqa: S506 - a safe loader
        except (yaml.YAMLError, RecursionError, ValueError, TypeError, AttributeError):
            return  # parse_problem reports the syntax error or the nesting with its line
        if not isinstance(data, dict):
            return
        self._walk(data)
        for key, limit, name in (
            ("obstacles", self.max_obstacles, "max_obstacles"),
            ("factors", self.max_factors, "max_factors"),
        ):
            items = data.get(key)
            if isinstance(items, list) and len(items) > limit:
                _refuse(key, f"{len(items)} entries", limit, name)
        fence = data.get("geofence")
        if isinstance(fence, dict) and isinstance(fence.get("planes"), list):
            n = len(fence["planes"])
            if n > self.max_geofence_planes:
                _refuse("geofence.planes", f"{n} planes", self.max_geofence_planes, "max_planes")
        steps = (
            (data.get("horizon") or {}).get("steps")
            if isinstance(data.get("horizon"), dict)
            else None
        )
        state = data.get("state")
        if isinstance(steps, int) and isinstance(state, dict):
            dim = sum(_dim(m) for m in state.values())
            self._check_horizon(steps, dim)

    def check_problem(self, problem: Problem) -> None:
        """Every limit on the validated problem (the authoritative figures)."""
        if len(problem.obstacles) > self.max_obstacles:
            _refuse("obstacles", f"{len(problem.obstacles)}", self.max_obstacles, "max_obstacles")
        if len(problem.factors) > self.max_factors:
            _refuse("factors", f"{len(problem.factors)}", self.max_factors, "max_factors")
        if problem.geofence is not None:
            n = len(problem.geofence.halfspaces())
            if n > self.max_geofence_planes:
                _refuse("geofence", f"{n} planes", self.max_geofence_planes, "max_geofence_planes")
        steps = problem.horizon.steps
        nx = sum(manifolds.dim(m) for m in problem.state.values())
        nu = sum(c.dim for c in problem.controls.values())
        self._check_horizon(steps, nx)
        s = problem.solver
        iters = s.iterations if s.mode == "realtime" else s.max_iterations
        cost = iters * steps * (nx + nu)
        if cost > self.max_iteration_cost:
            path = "solver.iterations" if s.mode == "realtime" else "solver.max_iterations"
            _refuse(
                path,
                f"{iters} iterations x {steps} steps x {nx + nu} dimensions = {cost}",
                self.max_iteration_cost,
                "max_iteration_cost",
            )

    def check_graph(self, factor_count: int) -> None:
        if factor_count > self.max_graph_factors:
            _refuse(
                "factors",
                f"{factor_count} graph factors",
                self.max_graph_factors,
                "max_graph_factors",
            )

    def deadline_ms(self, problem: Problem) -> float:
        """The deadline every solve of this problem runs under."""
        s = problem.solver
        tick_ms = 1000.0 / s.rate_hz if s.rate_hz else problem.horizon.dt * 1000.0
        own = s.deadline_ms if s.deadline_ms is not None else self.deadline_ticks * tick_ms
        return min(own, self.max_deadline_ms)

    def with_deadline(self, problem: Problem) -> Problem:
        """A copy of problem whose solver config carries the deadline (what the solver reads)."""
        solver = problem.solver.model_copy(update={"deadline_ms": self.deadline_ms(problem)})
        return problem.model_copy(update={"solver": solver})

    # ------------------------------------------------------------------------- internals

    def _check_horizon(self, steps: int, dim: int) -> None:
        if steps * dim > self.max_horizon_states:
            _refuse(
                "horizon.steps",
                f"{steps} steps x state dimension {dim} = {steps * dim}",
                self.max_horizon_states,
                "max_horizon_states",
            )

    def _walk(self, data: Any) -> None:
        """Expression tokens, iteratively; YAML aliases are counted once. The nesting depth is
        schemas/load.py's to refuse (invalid_problem); this walk just stops below it."""
        seen: set[int] = set()
        tokens = 0
        stack: list[tuple[Any, int, str]] = [(data, 0, "")]
        while stack:
            node, depth, where = stack.pop()
            if depth > _MAX_WALK_DEPTH:
                continue
            if isinstance(node, dict | list):
                if id(node) in seen:
                    continue
                seen.add(id(node))
                items = node.items() if isinstance(node, dict) else enumerate(node)
                for k, v in items:
                    if isinstance(node, dict) and k in _NOT_EXPRESSIONS:
                        continue
                    path = (
                        f"{where}[{k}]"
                        if isinstance(node, list)
                        else f"{where}.{k}"
                        if where
                        else str(k)
                    )
                    stack.append((v, depth + 1, path))
            elif isinstance(node, str):
                tokens += len(_TOKEN.findall(node))
                if tokens > self.max_expression_tokens:
                    _refuse(
                        where,
                        f"more than {tokens - 1} tokens",
                        self.max_expression_tokens,
                        "max_expression_tokens",
                    )


def _dim(manifold: Any) -> int:
    try:
        return manifolds.dim(str(manifold))
    except Exception:  # an unknown manifold: parse_problem names it
        return 0


def _refuse(path: str, what: str, limit: float, name: str) -> None:
    raise InputError("limit_exceeded", f"{what} is over the limit {name} = {limit:g}", path)
