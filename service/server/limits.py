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
from schemas.load import RecursiveAliasError, expanded_size
from schemas.problem import Problem
from service.errors import InputError

# a name in any script (Python reads `ｐｉ` as `pi`), a number, `**`, or any other character:
# whatever a string holds is counted, not only what the expression language would accept
_TOKEN = re.compile(r"[^\W\d]\w*|\d+\.?\d*(?:[eE][-+]?\d+)?|\*\*|\S")
_NOT_EXPRESSIONS = frozenset({"description", "name"})  # free text, not expression source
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
        5000,
        ge=1,
        description="tokens (names in any script, numbers, operators, any other character) of "
        "all the problem's strings, a string an alias repeats counted each time",
    )
    max_expanded_values: int = Field(
        50000,
        ge=100,
        description="values of a swap's YAML once its aliases are expanded (the largest shipped "
        "problem has 170): checked before validation, which costs about 0.3 us per value",
    )
    max_parameter_values: int = Field(
        10000, ge=1, description="numbers in one model parameter (a matrix counts rows x cols)"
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
        try:
            values = expanded_size(data, self.max_expanded_values)
        except RecursiveAliasError:
            return  # parse_problem names it
        if values > self.max_expanded_values:
            what = f"more than {self.max_expanded_values} values once aliases are expanded"
            _refuse("yaml", what, self.max_expanded_values, "max_expanded_values")
        self._check_parameters(data.get("model"))
        self._count_tokens(data)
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

    def _check_parameters(self, model: Any) -> None:
        params = model.get("parameters") if isinstance(model, dict) else None
        if not isinstance(params, dict):
            return
        for name, value in params.items():
            n = _numbers(value, self.max_parameter_values)
            if n > self.max_parameter_values:
                _refuse(
                    f"model.parameters.{name}",
                    f"more than {self.max_parameter_values} numbers",
                    self.max_parameter_values,
                    "max_parameter_values",
                )

    def _count_tokens(self, data: dict) -> None:
        """Expression tokens of the document with every alias expanded (a shared node's count is
        worked out once and added at each use: linear time). Over the limit: refused with the
        path of the string at which the count passes it, in document order."""
        limit = self.max_expression_tokens
        counts = _token_counts(data, limit)
        if counts.get(id(data), 0) <= limit:
            return
        node, where, before = data, "", 0
        while isinstance(node, dict | list):
            for k, v in _children(node):
                n = counts.get(id(v), 0) if isinstance(v, dict | list) else _tokens(v)
                if before + n > limit:
                    node = v
                    where = (
                        f"{where}[{k}]" if isinstance(k, int) else f"{where}.{k}" if where else k
                    )
                    break
                before += n
            else:  # unreachable: the children add up to the total
                break
        _refuse(where, f"more than {limit} tokens", limit, "max_expression_tokens")


def _children(node: dict | list) -> list[tuple[Any, Any]]:
    if isinstance(node, list):
        return list(enumerate(node))
    return [(str(k), v) for k, v in node.items() if k not in _NOT_EXPRESSIONS]


def _tokens(value: Any) -> int:
    return len(_TOKEN.findall(value)) if isinstance(value, str) else 0


def _token_counts(data: Any, cap: int) -> dict[int, int]:
    """Per container (by id): its tokens with aliases expanded, capped at cap + 1. Iterative;
    a node inside itself (a recursive alias, which parse_problem refuses) counts 0 there."""
    counts: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[Any, bool]] = [(data, False)]
    while stack:
        node, done = stack.pop()
        if not isinstance(node, dict | list) or (id(node) in counts and not done):
            continue
        kids = [v for _, v in _children(node)]
        if done:
            open_nodes.discard(id(node))
            total = sum(
                counts.get(id(v), 0) if isinstance(v, dict | list) else _tokens(v) for v in kids
            )
            counts[id(node)] = min(total, cap + 1)
            continue
        if id(node) in open_nodes:
            continue
        open_nodes.add(id(node))
        stack.append((node, True))
        stack.extend((v, False) for v in kids if isinstance(v, dict | list))
    return counts


def _numbers(value: Any, cap: int) -> int:
    """Scalars of a (nested) list, aliases expanded, counting stopped past cap."""
    if not isinstance(value, list):
        return 1
    sizes: dict[int, int] = {}
    stack: list[tuple[list, bool]] = [(value, False)]
    while stack:
        node, done = stack.pop()
        if done:
            total = sum(sizes.get(id(x), 0) if isinstance(x, list) else 1 for x in node)
            sizes[id(node)] = min(total, cap + 1)
        elif id(node) not in sizes:
            sizes[id(node)] = 0  # a list inside itself counts 0 there
            stack.append((node, True))
            stack.extend((x, False) for x in node if isinstance(x, list) and id(x) not in sizes)
    return sizes[id(value)]


def _dim(manifold: Any) -> int:
    try:
        return manifolds.dim(str(manifold))
    except Exception:  # an unknown manifold: parse_problem names it
        return 0


def _refuse(path: str, what: str, limit: float, name: str) -> None:
    raise InputError("limit_exceeded", f"{what} is over the limit {name} = {limit:g}", path)
