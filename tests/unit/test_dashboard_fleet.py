"""web/fleet.py: the dashboard's pairwise clearances of the vehicles on the network."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.fleet import wire_translation
from schemas.messages import Plan
from web.fleet import clearances, closest_pair, fleet_line, position_of
from web.status import Snapshot, markdown


def _plan(states: list[dict]) -> Plan:
    return Plan.model_construct(states=states)


def test_positions_from_a_plans_first_state() -> None:
    assert position_of(_plan([{"pose": [1.0, 2.0, 0.5]}]), ("pose", "SE2")).tolist() == [1, 2]
    se3 = {"T": [1.0, 0.0, 0.0, 0.0, 4.0, 5.0, 6.0]}
    assert position_of(_plan([se3]), ("T", "SE3")).tolist() == [4, 5, 6]
    assert position_of(_plan([{"pose": [float("nan"), 0.0, 0.0]}]), ("pose", "SE2")) is None
    assert position_of(_plan([{"p": [0.0, 0.0]}]), ("pose", "SE2")) is None  # not its component
    assert position_of(None, ("pose", "SE2")) is None
    with pytest.raises(ValueError, match="SO3 has no translation"):
        wire_translation("SO3", [1.0, 0.0, 0.0, 0.0])


def test_clearances_nearest_first_and_the_closest_pair() -> None:
    pos = {
        "a": np.array([0.0, 0.0]),
        "b": np.array([3.0, 4.0]),
        "c": np.array([1.0, 0.0, 7.0]),  # a 3-D vehicle beside 2-D ones: their common x, y
        "d": np.array([3.0, 4.5]),
    }
    assert clearances("a", pos) == [("c", 1.0), ("b", 5.0), ("d", pytest.approx(5.408, 1e-3))]
    assert closest_pair(pos) == ("b", "d", 0.5)
    line = fleet_line("a", pos, most=2)
    assert line == "**fleet** nearest: `c` 1.00 m · `b` 5.00 m (+1) · closest pair `b`/`d` 0.50 m"
    assert fleet_line("a", {"a": pos["a"]}) == ""  # alone: no line
    assert fleet_line("z", pos) == ""  # not on the network (yet)


def test_the_status_panel_shows_the_fleet_line() -> None:
    snap = Snapshot("a", "rover", None, None, None, 0.0, 0.0, 0, False, "none")
    assert "fleet" not in markdown(snap)
    snap.fleet = "**fleet** nearest: `b` 5.00 m"
    assert markdown(snap).endswith("**fleet** nearest: `b` 5.00 m")


def test_planned_paths_in_3d_and_the_scene_draws_the_other_vehicles() -> None:
    import viser

    from web.fleet import planned_path
    from web.scene import Scene

    plan = _plan([{"pose": [0.0, 0.0, 0.0]}, {"pose": [0.1, 0.2, 0.3]}])
    assert planned_path(plan, ("pose", "SE2")).tolist() == [[0, 0, 0], [0.1, 0.2, 0]]
    assert planned_path(_plan([{"pose": [0.0, 0.0, 0.0]}, {}]), ("pose", "SE2")) is None
    assert planned_path(_plan([{"p": [0.0, float("inf"), 1.0]}]), ("p", "R3")) is None
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = Scene(server)
        path = np.array([[1.0, 2.0, 0.0], [1.5, 2.0, 0.0], [2.0, 2.5, 0.0]])
        scene.update_fleet({"b": path, "c": path + 1.0})
        assert sorted(scene.neighbours) == ["b", "c"]
        np.testing.assert_allclose(scene.neighbours["b"].body.position, [1.0, 2.0, 0.0])
        assert scene.neighbours["c"].path.points.shape == (2, 2, 3)  # two segments
        scene.update_fleet({"b": path[1:]})  # c gone, b moved on
        assert list(scene.neighbours) == ["b"]
        np.testing.assert_allclose(scene.neighbours["b"].body.position, [1.5, 2.0, 0.0])
    finally:
        server.stop()
