"""The factor graph drawn where it lives: variables at the predicted states, factors beside the
variables they connect, edges between them, each factor coloured by its whitened residual.

State nodes x_k (one per step, standing for its R, p, v variables) sit on the predicted
positions; control nodes u_k sit between x_k and x_k+1, a little below, so the two kinds never
overlap. Each factor kind gets its own lane above the state it constrains (below, for factors on
controls only), and the groups of one kind (`vcbf[ball]`, `vcbf[post]`) sit side by side across
the trajectory, so stacked factors stay apart. A model without a position (a cart-pole) has no
path to hang the graph on: its states are laid out in a row along x instead.

Which variables a factor connects comes from the service's catalogue (web.catalogue). Hard
constraints (augmented Lagrangian) are a layer of their own per kind, `hard vcbf`, drawn as
sparkles, so they are told apart from the soft penalties of the same kind at a glance.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import viser

from web.catalogue import Catalogue, Factor, kind_rank
from web.colors import residual_rgb
from web.geometry import Body, positions

STATE_NODE = (30, 30, 30)
CONTROL_NODE = (150, 60, 200)
CONTROL_DROP_M = 0.12
LANE_M = 0.07  # vertical spacing between factor kinds
SLOT_M = 0.04  # sideways spacing between groups of one kind (vcbf[ball], vcbf[post], …)
NODE_SIZE = 0.04
FACTOR_SIZE = 0.028
ACTIVE_SIZE = 0.05  # an active one-sided constraint is drawn larger …
IDLE_SIZE = 0.014  # … and an inactive one smaller, so the active ones stand out
ROW_M = 4.0  # without a position: x_0..x_N in a row this long along x …
ROW_Z = 1.0  # … at this height (above an attitude-only vehicle frame at the origin)


class KindLayer:
    """Nodes and edges of one factor kind: toggled together from the GUI."""

    def __init__(
        self, server: viser.ViserServer, kind: str, visible: bool, hinge: bool, hard: bool = False
    ):
        root = f"/graph/factors/{kind.replace(' ', '_')}"
        shape = "sparkle" if hard else "square"

        def cloud(name: str, size: float):
            return server.scene.add_point_cloud(
                f"{root}/{name}",
                np.zeros((1, 3), dtype=np.float32),
                (0, 0, 0),
                point_size=size,
                point_shape=shape,
                precision="float32",
                point_shading="flat",
                visible=False,
            )

        self.hinge, self.hard = hinge, hard
        self.nodes = cloud("nodes", ACTIVE_SIZE if hinge else FACTOR_SIZE)
        self.idle = cloud("idle", IDLE_SIZE)
        self.edges = server.scene.add_line_segments(
            f"{root}/edges",
            np.zeros((1, 2, 3)),
            np.zeros((1, 2, 3), dtype=np.uint8),
            thickness=0.006,
            visible=False,
        )
        self.visible = visible
        self._filled: dict[str, bool] = {}  # which handles hold something to show

    def set_hinge(self, hinge: bool) -> None:
        """A kind first seen before the problem said it is one-sided (`speed_limit`)."""
        if hinge != self.hinge:
            self.hinge = hinge
            self.nodes.point_size = ACTIVE_SIZE if hinge else FACTOR_SIZE

    def show(self, visible: bool) -> None:
        self.visible = visible
        for key, h in (("nodes", self.nodes), ("idle", self.idle), ("edges", self.edges)):
            h.visible = visible and self._filled.get(key, False)

    def update(
        self,
        nodes: np.ndarray,
        colors: np.ndarray,
        idle: np.ndarray,
        edges: np.ndarray,
        edge_colors: np.ndarray,
    ) -> None:
        self._set("nodes", self.nodes, nodes[~idle], colors[~idle])
        self._set("idle", self.idle, nodes[idle], colors[idle])
        if len(edges):
            self.edges.points = edges
            self.edges.colors = edge_colors
        self._filled["edges"] = len(edges) > 0
        self.edges.visible = self.visible and len(edges) > 0

    def _set(self, key: str, cloud, pts: np.ndarray, cols: np.ndarray) -> None:
        if len(pts):
            cloud.points = pts.astype(np.float32)
            cloud.colors = cols
        self._filled[key] = len(pts) > 0
        cloud.visible = self.visible and len(pts) > 0


def sideways(xs: np.ndarray) -> np.ndarray:
    """(n, 3) horizontal unit vectors across the trajectory at each state (x̂ where it is still)."""
    tangent = np.gradient(xs, axis=0) if len(xs) > 1 else np.zeros_like(xs)
    across = np.cross(tangent, [0.0, 0.0, 1.0])
    norm = np.linalg.norm(across, axis=1, keepdims=True)
    return np.where(norm > 1e-6, across / np.maximum(norm, 1e-9), [1.0, 0.0, 0.0])


class GraphView:
    def __init__(self, server: viser.ViserServer, on_new_kind: Callable[[str], bool]):
        """on_new_kind(kind) adds the GUI toggle for a kind seen for the first time and answers
        whether it starts visible."""
        self.server = server
        self._on_new_kind = on_new_kind
        z1 = np.zeros((1, 3), dtype=np.float32)
        self.states = server.scene.add_point_cloud(
            "/graph/variables/x",
            z1,
            STATE_NODE,
            point_size=NODE_SIZE,
            point_shape="circle",
            precision="float32",
        )
        self.controls = server.scene.add_point_cloud(
            "/graph/variables/u",
            z1,
            CONTROL_NODE,
            point_size=NODE_SIZE,
            point_shape="diamond",
            precision="float32",
        )
        self.layers: dict[str, KindLayer] = {}
        self._lanes: dict[str, tuple[str, int]] = {}
        self._layout_key: tuple | None = None
        self._layout: dict[str, KindLayout] = {}
        self.body: Body | None = None
        self.catalogue = Catalogue()

    def set_problem(self, body: Body | None, catalogue: Catalogue) -> None:
        """Where the states keep the position, and what each factor connects."""
        self.body, self.catalogue = body, catalogue
        self._layout_key = None

    def show_variables(self, visible: bool) -> None:
        self.states.visible = visible
        self.controls.visible = visible

    def show_kind(self, kind: str, visible: bool) -> None:
        if kind in self.layers:
            self.layers[kind].show(visible)

    def _lane(self, layer: str, f: Factor) -> tuple[str, int]:
        """Above the states for factors on a state, below the controls for factors on controls
        only; one lane per layer, stable for the dashboard's lifetime."""
        lane = self._lanes.get(layer)
        if lane is None:
            side = "x" if any(t == "x" for t, _ in f.variables) else "u"
            used = sum(1 for s, _ in self._lanes.values() if s == side)
            lane = self._lanes[layer] = (side, used + 1)
        return lane

    def update(self, states: list, residuals: dict[str, float]) -> None:
        """states: the plan's x_0..x_N; residuals: factor name → whitened residual norm."""
        if self.body is not None and self.body.position is None:
            xs = row(len(states))
        else:
            xs = positions(states, self.body)
        us = 0.5 * (xs[:-1] + xs[1:]) - np.array([0.0, 0.0, CONTROL_DROP_M])
        self.states.points = xs.astype(np.float32)
        if len(us):
            self.controls.points = us.astype(np.float32)
        nodes = np.vstack([xs, us])  # variable positions: x_0..x_N then u_0..u_N-1
        across = sideways(xs)
        layouts = self._layouts(tuple(residuals), len(xs) - 1)
        for kind, lay in layouts.items():
            layer = self.layers.get(kind)
            hinge = bool(lay.hinge.any())
            if layer is None:
                visible = self._on_new_kind(kind)
                layer = KindLayer(self.server, kind, visible, hinge, lay.hard)
                self.layers[kind] = layer
            layer.set_hinge(hinge)
            if layer.visible:
                r = np.fromiter((residuals[n] for n in lay.names), float, len(lay.names))
                layer.update(*lay.draw(nodes, across, r))
        for kind in set(self.layers) - set(layouts):
            self.layers[kind].update(*_empty())

    def _layouts(self, names: tuple[str, ...], steps: int) -> dict[str, KindLayout]:
        """Where each factor attaches, worked out once per catalogue (it only changes when the
        problem is swapped), so a frame is a few vectorised numpy operations per layer. A name
        the catalogue does not hold is not drawn."""
        key = (names, steps, self.catalogue.id, len(self.catalogue))
        if self._layout_key != key:
            by_layer: dict[str, list[Factor]] = {}
            for name in names:
                f = self.catalogue.get(name)
                if f is not None:
                    by_layer.setdefault(layer_of(f), []).append(f)
            self._layout = {
                layer: KindLayout(by_layer[layer], steps, *self._lane(layer, by_layer[layer][0]))
                for layer in sorted(by_layer, key=lambda k: kind_rank(by_layer[k][0].kind))
            }
            self._layout_key = key
        return self._layout


def layer_of(f: Factor) -> str:
    """The graph layer (and GUI toggle) a factor is drawn in: its kind, `hard <kind>` if hard."""
    return f"hard {f.kind}" if f.hard else f.kind


class KindLayout:
    """Index arrays placing one kind's factors: which variables each connects, its lane, its
    sideways slot. Variables are rows of [x_0..x_N, u_0..u_N-1]."""

    def __init__(self, factors: list[Factor], steps: int, side: str, lane: int):
        groups = sorted({f.group for f in factors})
        slot = {g: i - (len(groups) - 1) / 2 for i, g in enumerate(groups)}
        ends: list[list[int]] = []
        keep: list[int] = []
        for i, f in enumerate(factors):
            rows = [
                k if t == "x" else steps + 1 + k
                for t, k in f.variables
                if 0 <= k < (steps + 1 if t == "x" else steps)
            ]
            if rows:
                ends.append(rows)
                keep.append(i)
        kept = [factors[i] for i in keep]
        self.names = [f.name for f in kept]
        width = max((len(e) for e in ends), default=1)
        self.ends = np.array([e + [e[0]] * (width - len(e)) for e in ends], dtype=int).reshape(
            -1, width
        )
        self.count = np.array([len(e) for e in ends], dtype=float)
        self.mask = np.arange(width)[None, :] < self.count[:, None]
        # The state each node is displaced sideways at: its first state, or the step of u_k.
        self.at = np.array([e[0] if e[0] <= steps else e[0] - steps - 1 for e in ends], dtype=int)
        self.slot = np.array([slot[f.group] for f in kept], dtype=float)
        self.lift = np.array([0.0, 0.0, LANE_M * lane * (1 if side == "x" else -1)])
        self.hinge = np.array([f.hinge for f in kept], dtype=bool)
        self.hard = any(f.hard for f in kept)
        self.edge_factor, self.edge_var = np.nonzero(self.mask)
        self.edge_var = self.ends[self.edge_factor, self.edge_var]

    def draw(
        self, variables: np.ndarray, across: np.ndarray, r: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """(nodes, colours, idle, edges, edge colours) for residuals r (in self.names order)."""
        ends = variables[self.ends] * self.mask[:, :, None]
        nodes = ends.sum(axis=1) / self.count[:, None] + self.lift
        nodes += SLOT_M * self.slot[:, None] * across[self.at]
        colors = residual_rgb(r, self.hinge)
        idle = self.hinge & (r == 0.0)
        edges = np.stack([nodes[self.edge_factor], variables[self.edge_var]], axis=1)
        edge_colors = np.repeat(colors[self.edge_factor][:, None, :], 2, axis=1)
        return nodes, colors, idle, edges.astype(np.float32), edge_colors


def row(n: int) -> np.ndarray:
    """(n, 3) places for x_0..x_N of a model without a position: a row along x."""
    xs = np.zeros((n, 3))
    xs[:, 0] = np.linspace(-ROW_M / 2, ROW_M / 2, n) if n > 1 else 0.0
    xs[:, 2] = ROW_Z
    return xs


def _empty() -> tuple[np.ndarray, ...]:
    return (
        np.zeros((0, 3)),
        np.zeros((0, 3), dtype=np.uint8),
        np.zeros(0, dtype=bool),
        np.zeros((0, 2, 3), dtype=np.float32),
        np.zeros((0, 2, 3), dtype=np.uint8),
    )
