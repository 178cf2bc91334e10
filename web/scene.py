"""The 3D scene: reference and predicted trajectories, the vehicle, its trail, obstacles with their
safety shells and predicted motion, the geofence, and the setpoint being sent.

A 2-D model (a rover's SE2 pose) is drawn on the ground, z = 0, with its heading as the yaw; its
obstacles (discs) as short cylinders and its geofence half-planes as low walls. A model without
a position draws no path: its states are plotted over the horizon instead (web.plots.StatePlots).

Every handle is made once and then only has its properties assigned, so a frame is a handful of
small property updates that viser coalesces per client if a browser falls behind.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
import viser

from schemas.messages import ObstaclePrediction, Plan, Setpoint
from schemas.problem import BoxGeofence, Problem
from service.rotations import quat_to_matrix
from web.framing import Frame, frame_problem
from web.geometry import (
    Body,
    attitude,
    box_edges,
    lift,
    plane_patch,
    polyline,
    positions,
    wall_patch,
)

REFERENCE = (255, 140, 0)
PATH = (250, 200, 140)
PREDICTED = (30, 110, 230)
TRAIL = (120, 120, 120)
OBSTACLE = (200, 40, 40)
FENCE = (60, 160, 60)
FENCE_ACTIVE = (230, 50, 50)
SETPOINT = (20, 170, 90)
FAILSAFE = (230, 50, 50)
NEIGHBOUR = (140, 80, 200)  # another vehicle of the fleet and its plan
NEIGHBOUR_RADIUS_M = 0.12

TRAIL_POINTS = 600
HOVER_ARROW_M = 0.35  # arrow length at hover thrust
Z_RANGE = (0.0, 3.0)  # vertical cylinders are unbounded: draw this band (or the geofence's)
Z_FLAT = (0.0, 0.5)  # a 2-D model's discs and fence walls stand this high on the ground


class ObstacleView:
    """One obstacle: its body, its translucent shell at radius + margin, its predicted track."""

    def __init__(
        self, server: viser.ViserServer, o: ObstaclePrediction, z_range: tuple[float, float]
    ):
        root = f"/obstacles/{o.name}"
        self.shape, self.radius, self.margin = o.shape, o.radius, o.margin
        # A 2-D obstacle is a disc whichever its shape: a short cylinder on the ground.
        self.flat = bool(o.positions) and len(o.positions[0]) == 2
        if self.flat:
            z_range = Z_FLAT
        self.z_mid = 0.5 * (z_range[0] + z_range[1])
        height = z_range[1] - z_range[0]
        self.round = o.shape == "sphere" and not self.flat

        def solid(name: str, r: float, **kw):
            if self.round:
                return server.scene.add_icosphere(f"{root}/{name}", r, OBSTACLE, **kw)
            return server.scene.add_cylinder(f"{root}/{name}", r, height, OBSTACLE, **kw)

        shell = o.radius + o.margin
        self.body = solid("body", o.radius)
        self.shell = solid("shell", shell, opacity=0.22, cast_shadow=False)
        # Where the service predicts it at the end of the horizon.
        self.ghost = solid("ghost", shell, wireframe=True, opacity=0.35, visible=False)
        self.track = server.scene.add_line_segments(
            f"{root}/track", np.zeros((1, 2, 3)), OBSTACLE, thickness=0.015
        )
        self.label = server.scene.add_label(f"{root}/label", o.name, font_screen_scale=0.7)

    def update(self, o: ObstaclePrediction) -> None:
        pos = lift(np.asarray(o.positions, dtype=float))
        if not self.round:
            pos[:, 2] = self.z_mid
        now = pos[0]
        self.body.position = now
        self.shell.position = now
        top = (o.radius + o.margin) if self.round else self.z_mid
        self.label.position = now + np.array([0.0, 0.0, top + 0.15])
        moving = bool(np.linalg.norm(pos[-1] - pos[0]) > 1e-3)
        self.track.visible = moving
        self.ghost.visible = moving
        if moving:
            self.track.points = polyline(pos)
            self.ghost.position = pos[-1]
        if o.radius != self.radius or o.margin != self.margin:
            # The service can update an obstacle's radius at run time.
            self.body.radius = o.radius
            self.shell.radius = self.ghost.radius = o.radius + o.margin
            self.radius, self.margin = o.radius, o.margin

    def remove(self) -> None:
        for h in (self.body, self.shell, self.track, self.ghost, self.label):
            h.remove()


class NeighbourView:
    """Another vehicle on the network (a fleet, docs/fleet.md): its plan as a line, a marker at
    the plan's first state and its instance name."""

    def __init__(self, server: viser.ViserServer, name: str):
        root = f"/fleet/{name}"
        self.path = server.scene.add_line_segments(
            f"{root}/plan", np.zeros((1, 2, 3)), NEIGHBOUR, thickness=0.025
        )
        self.body = server.scene.add_icosphere(f"{root}/body", NEIGHBOUR_RADIUS_M, NEIGHBOUR)
        self.label = server.scene.add_label(f"{root}/label", name, font_screen_scale=0.7)

    def update(self, path: np.ndarray) -> None:
        self.path.points = polyline(path)
        self.body.position = path[0]
        self.label.position = path[0] + np.array([0.0, 0.0, NEIGHBOUR_RADIUS_M + 0.15])

    def remove(self) -> None:
        for h in (self.path, self.body, self.label):
            h.remove()


class Scene:
    def __init__(self, server: viser.ViserServer):
        self.server = server
        s = server.scene
        s.set_up_direction("+z")
        self.grid = s.add_grid("/ground", width=12.0, height=12.0, cell_size=0.5, plane="xy")
        self.reference = s.add_line_segments(
            "/reference", np.zeros((1, 2, 3)), REFERENCE, thickness=0.02
        )
        # the whole reference path, drawn from the problem as soon as it is known
        self.path = s.add_line_segments(
            "/reference_path", np.zeros((1, 2, 3)), PATH, thickness=0.01, visible=False
        )
        self.predicted = s.add_line_segments(
            "/predicted", np.zeros((1, 2, 3)), PREDICTED, thickness=0.03
        )
        self.trail = s.add_line_segments("/trail", np.zeros((1, 2, 3)), TRAIL, thickness=0.012)
        self.vehicle = s.add_frame("/vehicle", axes_length=0.25, axes_radius=0.008)
        arms = np.array([[[-1, -1, 0], [1, 1, 0]], [[-1, 1, 0], [1, -1, 0]]]) * 0.12
        self.arms = s.add_line_segments("/vehicle/arms", arms, (40, 40, 40), thickness=0.02)
        # A ground vehicle (a planar heading) gets an arrowhead chassis pointing along body x.
        tip, back = np.array([0.22, 0.0, 0.0]), np.array([[-0.12, 0.12, 0.0], [-0.12, -0.12, 0.0]])
        chassis = np.array([[tip, back[0]], [back[0], back[1]], [back[1], tip]])
        self.chassis = s.add_line_segments(
            "/vehicle/chassis", chassis, (40, 40, 40), thickness=0.025, visible=False
        )
        self.setpoint = s.add_arrows(
            "/setpoint",
            np.zeros((1, 2, 3)),
            SETPOINT,
            shaft_radius=0.012,
            head_radius=0.03,
            head_length=0.06,
            visible=False,
        )
        self.fence = s.add_line_segments(
            "/geofence/edges", np.zeros((1, 2, 3)), FENCE, thickness=0.015, visible=False
        )
        self.fence_planes: list = []
        self.obstacles: dict[str, ObstacleView] = {}
        self.neighbours: dict[str, NeighbourView] = {}
        self._trail: deque[np.ndarray] = deque(maxlen=TRAIL_POINTS)
        self._problem: Problem | None = None
        self.body: Body | None = None  # None until the problem is known: the quadrotor layout
        self._z_range = Z_RANGE
        self.following = False
        self.framed: Frame | None = None
        server.initial_camera.position = (3.2, -4.4, 3.4)
        server.initial_camera.look_at = (0.0, 0.3, 0.6)

    # ------------------------------------------------------------------------------- problem

    def set_problem(
        self,
        problem: Problem | None,
        path: Sequence[Sequence[float]] = (),
        radii: dict[str, float] | None = None,
    ) -> None:
        """Draw what the problem file fixes: the geofence (boxes as edges, half-spaces as
        translucent patches around the reference; in 2-D, walls standing on the ground)."""
        self._problem = problem
        self.body = Body.of(problem.state, problem.position) if problem else None
        planar = self.body is not None and self.body.attitude_manifold in ("SO2", "SE2")
        self.arms.visible = not planar
        self.chassis.visible = planar
        for h in self.fence_planes:
            h.remove()
        self.fence_planes = []
        fence = problem.geofence if problem else None
        self.fence.visible = fence is not None
        flat = fence is not None and len(fence.halfspaces()[0].normal) == 2
        if isinstance(fence, BoxGeofence) and not flat:
            z_range = (fence.min[2], fence.max[2])
        else:
            z_range = Z_RANGE
        if z_range != self._z_range:
            self._z_range = z_range
            for view in self.obstacles.values():
                view.remove()
            self.obstacles.clear()  # redrawn at the next plan with the new height
        path, radii = list(path), dict(radii or {})
        self._draw_problem_world(problem, path, radii)
        if problem is not None:
            self.frame_problem(problem, path, radii, planar or problem.position_dim == 2)
        if fence is None:
            return
        if isinstance(fence, BoxGeofence):
            lo, hi = np.array(fence.min, float), np.array(fence.max, float)
            if flat:  # a rectangle on the ground: its walls
                lo, hi = np.append(lo, Z_FLAT[0]), np.append(hi, Z_FLAT[1])
            self.fence.points = box_edges(lo, hi)
            return
        self.fence.visible = False
        for i, plane in enumerate(fence.halfspaces()):
            if flat:
                v, f, _ = wall_patch(np.array(plane.normal), plane.offset, np.zeros(2), 8.0, Z_FLAT)
            else:
                v, f = plane_patch(np.array(plane.normal), plane.offset, np.zeros(3), 6.0)
            self.fence_planes.append(
                self.server.scene.add_mesh_simple(
                    f"/geofence/plane{i}",
                    v,
                    f,
                    color=FENCE,
                    opacity=0.15,
                    side="double",
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )

    def _draw_problem_world(
        self, problem: Problem | None, path: list[list[float]], radii: dict[str, float]
    ) -> None:
        """Before any plan: the reference path over its duration and every obstacle where the
        file puts it at t = 0 (each plan then moves them to the service's prediction)."""
        self.path.visible = problem is not None and len(path) >= 2
        if self.path.visible:
            self.path.points = polyline(lift(np.array([p[1:] for p in path])))
        if problem is None:
            return
        self._update_obstacles(
            [
                ObstaclePrediction(
                    name=o.name,
                    shape=o.shape,
                    radius=o.radius,
                    margin=radii.get(o.name, o.radius) - o.radius,
                    positions=[list(o.center)],
                )
                for o in problem.obstacles
            ]
        )

    def frame_problem(
        self, problem: Problem, path: list[list[float]], radii: dict[str, float], planar: bool
    ) -> None:
        """Camera and grid on what the file places (web.framing): for browsers that connect
        later (the initial camera) and for those already looking."""
        f = frame_problem(problem, path, radii, planar, self._z_range)
        self.framed = f
        self.grid.remove()
        self.grid = self.server.scene.add_grid(
            "/ground",
            width=f.grid_size,
            height=f.grid_size,
            cell_size=f.cell,
            section_size=f.cell * 5,
            plane="xy",
            position=tuple(f.grid_center),
        )
        cam = self.server.initial_camera
        cam.position, cam.look_at = tuple(f.position), tuple(f.look_at)
        for client in self.server.get_clients().values():
            try:
                client.camera.look_at = f.look_at
                client.camera.position = f.position
            except AssertionError:
                pass  # this browser has not reported its camera yet: the initial one applies

    def follow(self, p: np.ndarray) -> None:
        """Keep every browser's camera on p at the distance and angle its user chose: a
        one-second horizon is a metre or two, too small to read from a fixed camera."""
        for client in self.server.get_clients().values():
            cam = client.camera
            try:
                # Assigning position moves look_at with it, so this is a pure translation.
                cam.position = cam.position + (np.asarray(p) - cam.look_at)
            except AssertionError:
                pass  # this browser has not reported its camera yet

    def reset_trail(self) -> None:
        self._trail.clear()
        self.trail.visible = False

    # --------------------------------------------------------------------------------- frame

    def update(
        self, plan: Plan, setpoint: Setpoint | None, active_planes: set[int] | None = None
    ) -> None:
        body = self.body
        pred = positions(plan.states, body)
        ref = positions(plan.reference, body)
        # The reference holds only the components it targets: no position, no line.
        has_path = body is None or body.position is not None
        has_ref = has_path and (
            body is None or bool(plan.reference) and body.position in plan.reference[0]
        )
        self.predicted.visible = has_path
        self.reference.visible = has_ref
        if has_path:
            self.predicted.points = polyline(pred)
        if has_ref:
            self.reference.points = polyline(ref)
        q = attitude(plan.states[0], body)
        self.vehicle.wxyz = q
        self.vehicle.position = pred[0]
        self.vehicle.visible = has_path or body is None or body.attitude is not None
        if self.following and has_path:
            self.follow(pred[len(pred) // 2])  # the middle of the plan: x_0 and x_N both in view
        if has_path:
            self._update_trail(pred[0])
        else:
            self.trail.visible = False
        self._update_setpoint(plan, setpoint, pred[0], quat_to_matrix(q))
        self._update_obstacles(plan.obstacles)
        self._update_fence(active_planes or set())

    def update_fleet(self, paths: dict[str, np.ndarray]) -> None:
        """The other vehicles of the fleet at their latest plans ((n, 3) planned positions per
        instance, web.fleet.FleetClearances.paths); one that is gone is removed."""
        for name in list(self.neighbours):
            if name not in paths:
                self.neighbours.pop(name).remove()
        for name, path in paths.items():
            view = self.neighbours.get(name)
            if view is None:
                view = self.neighbours[name] = NeighbourView(self.server, name)
            view.update(path)

    def _update_trail(self, p: np.ndarray) -> None:
        if self._trail and np.linalg.norm(p - self._trail[-1]) > 2.0:
            self._trail.clear()  # a jump means a restart or a new vehicle, not flight
        if not self._trail or np.linalg.norm(p - self._trail[-1]) > 0.01:
            self._trail.append(p.copy())
        if len(self._trail) >= 2:
            self.trail.points = polyline(np.array(self._trail))
            self.trail.visible = True

    def _update_setpoint(
        self, plan: Plan, sp: Setpoint | None, p: np.ndarray, R: np.ndarray
    ) -> None:
        """Thrust along body z, hover-length at hover thrust: the bridge's setpoint when it is
        streaming, else the plan's first control."""
        length = None
        color = SETPOINT
        if sp is not None and abs(sp.t - plan.t) < 1.0:
            hover = getattr(self._problem.model, "hover_thrust", 0.5) if self._problem else 0.5
            length = HOVER_ARROW_M * sp.thrust / max(hover, 1e-6)
            color = FAILSAFE if sp.source == "failsafe" else SETPOINT
        elif plan.controls and "thrust" in plan.controls[0]:
            model = self._problem.model if self._problem else None
            weight = getattr(model, "mass", 1.0) * getattr(model, "gravity", 9.81)
            length = HOVER_ARROW_M * plan.controls[0]["thrust"][0] / weight
        if length is None:
            self.setpoint.visible = False
            return
        tip = p + R[:, 2] * max(length, 1e-3)
        self.setpoint.points = np.array([[p, tip]], dtype=np.float32)
        self.setpoint.colors = np.array([color], dtype=np.uint8)
        self.setpoint.visible = True

    def _update_obstacles(self, obstacles: list[ObstaclePrediction]) -> None:
        names = {o.name for o in obstacles}
        for gone in set(self.obstacles) - names:
            self.obstacles.pop(gone).remove()
        for o in obstacles:
            if not o.positions:
                continue
            view = self.obstacles.get(o.name)
            if view is None or view.shape != o.shape:
                if view is not None:
                    view.remove()
                view = self.obstacles[o.name] = ObstacleView(self.server, o, self._z_range)
            view.update(o)

    def _update_fence(self, active: set[int]) -> None:
        """Planes (and the box) turn red while their geofence CBF is active."""
        for i, h in enumerate(self.fence_planes):
            h.color = FENCE_ACTIVE if i in active else FENCE
        if self.fence.visible:
            self.fence.colors = np.array(FENCE_ACTIVE if active else FENCE, dtype=np.uint8)
