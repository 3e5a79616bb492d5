"""The tick log: what a person opening a run's .rrd can rely on finding in it.

Every recording here is read back from disk with ``rr.chunk.RrdReader``.
"""

from __future__ import annotations

import inspect
import os
import re
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from funnels.behaviours import tick_log
from funnels.behaviours.tick_log import (
    STATUS_COLORS,
    STATUS_NAMES,
    VIEW_NAMES,
    NullLog,
    TickLog,
    node_entity_paths,
    ur5_urdf_path,
    value_map_view_name,
)

from _ticklog_helpers import ODD_NAMES, Recording, grid_mesh, run, small_tree, synthetic_frame, wide_tree

TESTS = Path(__file__).parent
N_TICKS = 12
IMAGE_TICKS = (3, 7)
LEFT_BASE = np.array([[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, 0.6], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
RIGHT_BASE = np.array([[1.0, 0.0, 0.0, 1.1], [0.0, 1.0, 0.0, 0.6], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def left_angles(k: int) -> np.ndarray:
    return np.array([0.1 * k, -1.2, 1.5, -1.8, -1.57, 0.05 * k])


def blackboard_at(k: int) -> dict[str, object]:
    """Blackboard writes of tick k: a number, a bool, a text, an array; not every tick."""
    if k % 3:
        return {}
    return {"/fold/attempt": k // 3, "/fold/done": k >= 9, "/fold/phase": f"phase {k // 3}",
            "/policy/grasp px": np.array([k, 2 * k])}


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Recording, object, TickLog]:
    """One run of the 10-node tree with odd names, logging every kind of data the facade takes."""
    path = tmp_path_factory.mktemp("full") / "runs" / "full.rrd"  # runs/ does not exist yet
    log = TickLog.open(tree_name="full", rrd_path=path, deterministic=True)
    root = small_tree()
    vertices, triangles = grid_mesh()

    def during(k: int) -> None:
        if k in IMAGE_TICKS:
            frame = synthetic_frame(k)
            log.image("camera/rgb", frame["rgb"])
            log.depth("camera/depth", frame["depth"])
            log.mask("camera/mask", frame["mask"])
        log.points2d("keypoints", [[10.0, 20.0 + k]], labels=["left shoulder"])
        log.arrows2d("policy/action", [[32.0, 32.0]], [[k, -k]])
        log.points3d("world/keypoints", [[0.1, 0.2, 0.01 * k]])
        log.mesh3d("world/cloth", vertices + np.float32(0.01 * k), triangles)
        log.scalar("metrics/iou", k / 100)
        if k == 5:
            log.tensor("policy/value_maps/fling", np.full((2, 8, 8), 0.5, np.float32))
            log.text("skills/fold", "sleeves folded", level="WARN")
        log.arms({"left": left_angles(k), "right": np.zeros(6)},
                 {"left": LEFT_BASE, "right": RIGHT_BASE} if k == 0 else None)

    ran = run(log, root, N_TICKS, dt=0.1, during=during, blackboard=blackboard_at)
    log.close(summary="full: SUCCESS in 12 ticks")
    return Recording(path), ran, log


# --------------------------------------------------------------------------- the tree
def test_every_node_has_one_status_per_tick(full_run) -> None:
    rec, ran, log = full_run
    assert log.path is not None and log.path.name == "full.rrd"
    assert set(log.node_paths) == set(ran.statuses)
    for name, path in log.node_paths.items():
        series = rec.series(path, "StateChange:state")
        assert [t for t, _ in series] == list(range(N_TICKS)), name
        assert [v[0] for _, v in series] == ran.statuses[name], name
    assert rec.sim_time == {k: pytest.approx(0.1 * k) for k in range(N_TICKS)}


def test_many_ticks_of_a_100_node_tree_cross_flushes_without_loss(tmp_path: Path) -> None:
    n = tick_log.FLUSH_TICKS * 2 + 17  # three sends, the last one partial
    log = TickLog.open(tree_name="wide", rrd_path=tmp_path / "wide.rrd", deterministic=True)
    ran = run(log, wide_tree(100), n)
    log.close()
    rec = Recording(tmp_path / "wide.rrd")
    assert len(log.node_paths) == 100
    for name, path in log.node_paths.items():
        series = rec.series(path, "StateChange:state")
        assert [t for t, _ in series] == list(range(n))
        assert [v[0] for _, v in series] == ran.statuses[name]


def test_lanes_are_in_tick_order_with_one_escaped_path_part_per_name(full_run) -> None:
    rec, _, log = full_run
    root = small_tree()
    names = [node.name for node in tick_log._preorder(root)]
    paths = node_entity_paths(root)
    assert list(paths) == names and paths == log.node_paths
    assert sorted(paths.values()) == list(paths.values())  # the state timeline's order is the tree's
    for name in ODD_NAMES:
        parts = re.split(r"(?<!\\)/", paths[name])
        assert parts[:3] == ["", "tree", "nodes"] and len(parts) == 4, paths[name]
        assert paths[name] in rec.entities("/tree/nodes/")


def test_status_lanes_carry_their_colours(full_run) -> None:
    rec, _, log = full_run
    for path in log.node_paths.values():
        (tick, values), = rec.series(path, "StateConfiguration:values")
        (_, colors), = rec.series(path, "StateConfiguration:colors")
        assert tick is None  # static: it holds for the whole recording
        assert values == list(STATUS_NAMES) and colors == list(STATUS_COLORS)


def test_feedback_messages_are_logged_when_they_change(full_run) -> None:
    rec, ran, log = full_run
    changed = 0
    for name, path in log.node_paths.items():
        logged = [(t, v[0]) for t, v in rec.series(path, "TextLog:text")]
        assert logged == ran.feedback.get(name, []), name
        changed += len(logged)
    # The scripted leaves change their message every other call, never in between.
    assert 0 < changed < N_TICKS * len(log.node_paths) / 2


def test_tree_graph_has_layout_edges_and_status_colours(full_run) -> None:
    rec, ran, log = full_run
    root = small_tree()
    nodes = tick_log._preorder(root)
    (_, ids), = rec.series("/tree/graph", "GraphNodes:node_ids")
    (_, labels), = rec.series("/tree/graph", "GraphNodes:labels")
    (_, positions), = rec.series("/tree/graph", "GraphNodes:positions")
    (_, edges), = rec.series("/tree/graph", "GraphEdges:edges")
    assert labels == [n.name for n in nodes] and len(set(ids)) == len(nodes)
    by_id = dict(zip(ids, nodes, strict=True))
    pos = dict(zip(ids, positions, strict=True))
    assert len(edges) == len(nodes) - 1
    for edge in edges:
        parent_id, child_id = edge["first"], edge["second"]
        assert by_id[child_id].parent is by_id[parent_id]
        assert pos[child_id][1] > pos[parent_id][1]  # children below their parent
    leaves_x = [pos[i][0] for i in ids if not by_id[i].children]
    assert leaves_x == sorted(leaves_x) and len(set(leaves_x)) == len(leaves_x)  # leaves never overlap
    colours = rec.series("/tree/graph", "GraphNodes:colors")
    assert [t for t, _ in colours] == list(range(N_TICKS))
    for k, row in colours:
        expected = [STATUS_COLORS[STATUS_NAMES.index(ran.statuses[n.name][k])] for n in nodes]
        assert row == expected


# --------------------------------------------------------------------------- the blackboard
def test_blackboard_changes_are_logged_at_their_ticks(full_run) -> None:
    rec, _, _ = full_run
    changed = [k for k in range(N_TICKS) if blackboard_at(k)]
    attempts = rec.series("/blackboard/fold/attempt", "Scalars:scalars")
    assert attempts == [(k, [float(k // 3)]) for k in changed]
    done = rec.series("/blackboard/fold/done", "Scalars:scalars")
    assert done == [(k, [1.0 if k >= 9 else 0.0]) for k in changed]
    phase = rec.series("/blackboard/fold/phase", "TextLog:text")
    assert phase == [(k, [f"/fold/phase = phase {k // 3}"]) for k in changed]
    grasp = rec.series(r"/blackboard/policy/grasp\ px", "TextLog:text")
    assert grasp == [(k, [f"/policy/grasp px = [{k}, {2 * k}]"]) for k in changed]


# --------------------------------------------------------------------------- the facade
def test_synthetic_images_are_at_their_ticks(full_run) -> None:
    rec, _, _ = full_run
    images = rec.series("/camera/rgb", "Image:buffer")
    assert [t for t, _ in images] == list(IMAGE_TICKS)
    for k, buffer in images:
        rgb = np.frombuffer(bytes(buffer[0]), np.uint8).reshape(synthetic_frame(k)["rgb"].shape)
        np.testing.assert_array_equal(rgb, synthetic_frame(k)["rgb"])
    depths = rec.series("/camera/depth", "DepthImage:buffer")
    assert [t for t, _ in depths] == list(IMAGE_TICKS)
    for k, buffer in depths:
        np.testing.assert_array_equal(np.frombuffer(bytes(buffer[0]), np.float32), synthetic_frame(k)["depth"].ravel())
    masks = rec.series("/camera/mask", "SegmentationImage:buffer")
    assert [t for t, _ in masks] == list(IMAGE_TICKS)
    np.testing.assert_array_equal(np.frombuffer(bytes(masks[0][1][0]), np.uint8),
                                  synthetic_frame(3)["mask"].ravel().astype(np.uint8))
    (tick, _), = rec.series("/camera/mask", "AnnotationContext:context")
    assert tick is None


def test_mesh_topology_is_sent_once_and_vertices_every_tick(full_run) -> None:
    rec, _, _ = full_run
    vertices, triangles = grid_mesh()
    (tick, tris), = rec.series("/world/cloth", "Mesh3D:triangle_indices")
    assert tick == 0
    np.testing.assert_array_equal(np.asarray(tris), triangles)
    positions = rec.series("/world/cloth", "Mesh3D:vertex_positions")
    assert [t for t, _ in positions] == list(range(N_TICKS))
    for k, xyz in positions:
        np.testing.assert_allclose(np.asarray(xyz), vertices + 0.01 * k, atol=1e-6)


def test_points_arrows_scalars_tensor_and_text(full_run) -> None:
    rec, _, _ = full_run
    keypoints = rec.series("/keypoints", "Points2D:positions")
    assert [(t, v) for t, v in keypoints] == [(k, [[10.0, 20.0 + k]]) for k in range(N_TICKS)]
    assert rec.series("/keypoints", "Points2D:labels")[0][1] == ["left shoulder"]
    arrows = rec.series("/policy/action", "Arrows2D:vectors")
    assert arrows == [(k, [[float(k), float(-k)]]) for k in range(N_TICKS)]
    points = rec.series("/world/keypoints", "Points3D:positions")
    assert [t for t, _ in points] == list(range(N_TICKS))
    assert rec.series("/metrics/iou", "Scalars:scalars") == [(k, [pytest.approx(k / 100)]) for k in range(N_TICKS)]
    assert rec.ticks("/policy/value_maps/fling", "Tensor:data") == [5]
    assert rec.series("/skills/fold", "TextLog:text") == [(5, ["sleeves folded"])]
    assert rec.series("/skills/fold", "TextLog:level") == [(5, ["WARN"])]


def test_two_arms_from_the_urdf_move_with_their_joints(full_run) -> None:
    rec, _, _ = full_run
    urdf = rr.urdf.UrdfTree.from_file_path(ur5_urdf_path())
    moving = [j for j in urdf.joints() if j.joint_type == "revolute"]
    assert len(moving) == 6
    for arm, base in (("left", LEFT_BASE), ("right", RIGHT_BASE)):
        # The model: link meshes logged once (static), each in its link's frame.
        meshes = rec.entities(f"/world/arms/{arm}/ur5/collision_geometries/mesh/")
        assert len(meshes) == 7
        for entity in meshes:
            assert rec.ticks(entity, "Asset3D:blob") == [None]
            (_, frame), = rec.series(entity, "CoordinateFrame:frame")
            assert frame[0].startswith(f"{arm}/")
        # The base: the URDF's root frame placed in the table frame (/world).
        (_, parent), = rec.series(f"/world/arms/{arm}/base", "Transform3D:parent_frame")
        (_, child), = rec.series(f"/world/arms/{arm}/base", "Transform3D:child_frame")
        (_, translation), = rec.series(f"/world/arms/{arm}/base", "Transform3D:translation")
        (_, mat), = rec.series(f"/world/arms/{arm}/base", "Transform3D:mat3x3")
        assert (parent, child) == (["tf#/world"], [f"{arm}/world"])
        np.testing.assert_allclose(translation[0], base[:3, 3])
        np.testing.assert_allclose(np.asarray(mat[0]).reshape(3, 3).T, base[:3, :3], atol=1e-7)  # column-major
        # The joints: one transform per revolute joint per tick, as rerun's URDF code computes it.
        for joint_index, joint in enumerate(moving):
            entity = f"/world/arms/{arm}/joints/{joint.name}"
            quats = rec.series(entity, "Transform3D:quaternion")
            assert [t for t, _ in quats] == list(range(N_TICKS))
            for k, quat in quats:
                angle = left_angles(k)[joint_index] if arm == "left" else 0.0
                want = joint.compute_transform(angle, clamp=False)
                np.testing.assert_allclose(quat[0], want.quaternion.as_arrow_array().to_pylist()[0], atol=1e-6)
                assert rec.series(entity, "Transform3D:child_frame")[k][1] == [f"{arm}/{joint.child_link}"]
            np.testing.assert_allclose(rec.series(entity, "Transform3D:translation")[0][1][0], joint.origin_xyz,
                                       atol=1e-7)
        # Fixed joints are static: only the six angles cost anything per tick.
        assert rec.ticks(f"/world/arms/{arm}/joints/world_joint", "Transform3D:translation") == [None]


# --------------------------------------------------------------------------- the recording
def test_deterministic_recordings_have_only_the_tick_and_sim_timelines(full_run, tmp_path: Path) -> None:
    rec, _, _ = full_run
    assert rec.timelines == {"tick", "sim_time"}
    log = TickLog.open(tree_name="wall", rrd_path=tmp_path / "wall.rrd")
    run(log, small_tree(), 3, during=lambda k: log.scalar("metrics/x", k))
    log.close()
    wall = Recording(tmp_path / "wall.rrd")
    assert wall.timelines == {"tick", "sim_time", "log_time"}


def test_the_recording_opens_on_the_default_layout(full_run) -> None:
    rec, _, _ = full_run
    views = rec.blueprint_views()
    assert set(views) == set(VIEW_NAMES)
    assert views[tick_log.VIEW_STATES] == "StateTimeline" and views[tick_log.VIEW_TREE] == "Graph"
    assert views[tick_log.VIEW_WORLD] == "3D" and views[tick_log.VIEW_CAMERA] == "2D"


def test_each_value_map_gets_its_own_view(tmp_path: Path) -> None:
    log = TickLog.open(tree_name="maps", rrd_path=tmp_path / "maps.rrd", deterministic=True)
    log.begin_tick(0, 0.0)
    for name in ("fling", "place", "fling"):
        log.tensor(f"policy/value_maps/{name}", np.zeros((3, 4, 4)))
    log.close()
    views = Recording(tmp_path / "maps.rrd").blueprint_views()
    expected = set(VIEW_NAMES) - {tick_log.VIEW_VALUE_MAPS}
    expected |= {value_map_view_name("/policy/value_maps/fling"), value_map_view_name("/policy/value_maps/place")}
    assert set(views) == expected


def test_close_is_idempotent_and_logs_the_summary(full_run) -> None:
    rec, _, log = full_run
    assert rec.series("/tree/summary", "TextLog:text") == [(N_TICKS - 1, ["full: SUCCESS in 12 ticks"])]
    size = log.path.stat().st_size
    log.close("again")
    log.scalar("metrics/iou", 1.0)  # after close: ignored, no error
    assert log.path.stat().st_size == size


# --------------------------------------------------------------------------- reliability
CRASHING_RUN = textwrap.dedent("""
    import signal
    import sys
    from tests._ticklog_helpers import run, synthetic_frame, wide_tree

    # Ctrl-C as in a terminal, even when pytest was started as a background job (which
    # ignores SIGINT, and a child inherits that).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from funnels.behaviours.tick_log import TickLog

    mode, path = sys.argv[1], sys.argv[2]
    root = wide_tree(40, **{mode: 12})   # the 'bomb' leaf goes off during tick 12
    log = TickLog.open(tree_name="crash", rrd_path=path, deterministic=True)

    def during(k):
        log.scalar("metrics/k", k)
        if k == 5:
            log.image("camera/rgb", synthetic_frame(k)["rgb"])

    # No try/finally, no close(): the log must finish the file by itself.
    run(log, root, 1000, during=during)
""")


@pytest.mark.parametrize("mode", ["raise_on", "interrupt_on"], ids=["exception", "ctrl-c"])
def test_a_run_killed_mid_tree_keeps_every_completed_tick(tmp_path: Path, mode: str) -> None:
    path = tmp_path / "crash.rrd"
    proc = subprocess.run(
        [sys.executable, "-c", CRASHING_RUN, mode, str(path)],
        cwd=TESTS.parent, capture_output=True, text=True, timeout=60,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent), os.environ.get("PYTHONPATH", "")])},
    )
    assert proc.returncode != 0
    assert ("RuntimeError: bomb broke on call 12" if mode == "raise_on" else "KeyboardInterrupt") in proc.stderr
    rec = Recording(path)
    lanes = rec.entities("/tree/nodes/")
    assert len(lanes) == 40
    for lane in lanes:
        assert rec.ticks(lane, "StateChange:state") == list(range(12)), lane
    assert rec.ticks("/metrics/k", "Scalars:scalars") == list(range(12))
    assert rec.ticks("/camera/rgb", "Image:buffer") == [5]
    assert rr.chunk.RrdReader(path).store()  # finished with a footer, not a torn file


def test_a_tick_that_raised_keeps_its_data_and_the_run_goes_on(tmp_path: Path) -> None:
    log = TickLog.open(tree_name="retry", rrd_path=tmp_path / "retry.rrd", deterministic=True)
    root = small_tree()
    log.set_tree(root)
    for k in range(5):
        log.begin_tick(k, float(k))
        log.scalar("metrics/k", k)
        if k == 2:
            continue  # the tick raised; the runner skipped end_tick and ticks on
        root.tick_once()
        log.end_tick(root, {})
    log.close()
    rec = Recording(tmp_path / "retry.rrd")
    for lane in log.node_paths.values():
        assert rec.ticks(lane, "StateChange:state") == [0, 1, 3, 4]
    assert rec.ticks("/metrics/k", "Scalars:scalars") == [0, 1, 2, 3, 4]


def test_logging_failures_are_reported_once_and_never_stop_the_task(tmp_path: Path, capfd) -> None:
    log = TickLog.open(tree_name="bad", rrd_path=tmp_path / "bad.rrd", deterministic=True)
    root = small_tree()

    def during(k: int) -> None:
        log.image("camera/rgb", np.zeros((4, 4, 7)))  # not an image
        log.arms({"left": np.zeros(5)})  # a UR5 has six joints
        log.scalar("metrics/iou", "high")  # not a number

    ran = run(log, root, 6, during=during)
    log.close()
    err = capfd.readouterr().err
    for what in ("image", "arms", "scalar"):
        assert len(re.findall(rf"warning: {what} failed", err)) == 1, err
    rec = Recording(tmp_path / "bad.rrd")
    for name, lane in log.node_paths.items():
        assert [v[0] for _, v in rec.series(lane, "StateChange:state")] == ran.statuses[name]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full to fill a disk")
def test_a_full_disk_is_reported_and_the_task_runs_on(capfd) -> None:
    log = TickLog.open(tree_name="full disk", rrd_path="/dev/full", deterministic=True)
    ran = run(log, small_tree(), 5, during=lambda k: log.image("camera/rgb", synthetic_frame(k)["rgb"]))
    log.close("done")
    assert log.path is None  # nothing was written, and the runner's summary must not claim a file
    assert len(ran.statuses["root/♥"]) == 5
    err = capfd.readouterr().err
    assert err.count("funnels tick log: warning") == 1 and "No space left on device" in err


def test_a_viewer_that_goes_away_neither_blocks_nor_breaks_the_run(tmp_path: Path, capfd) -> None:
    # A "viewer" that hangs up on every connection: the gRPC stream breaks at once.
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()

    def hang_up() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            conn.close()

    threading.Thread(target=hang_up, daemon=True).start()
    try:
        url = f"rerun+http://127.0.0.1:{server.getsockname()[1]}/proxy"
        log = TickLog.open(tree_name="gone", rrd_path=tmp_path / "gone.rrd", connect=url, deterministic=True)
        t0 = time.monotonic()
        ran = run(log, small_tree(), 50, during=lambda k: log.image("camera/rgb", synthetic_frame(k)["rgb"]))
        assert time.monotonic() - t0 < 2.0  # the ticks never waited for the viewer
        log.close()
    finally:
        server.close()
    assert capfd.readouterr().err.count("funnels tick log: warning") == 1
    rec = Recording(tmp_path / "gone.rrd")  # the file sink is unaffected
    lane = log.node_paths["root/♥"]
    assert [v[0] for _, v in rec.series(lane, "StateChange:state")] == ran.statuses["root/♥"]
    assert rec.ticks("/camera/rgb", "Image:buffer") == list(range(50))


# --------------------------------------------------------------------------- disabled
def test_no_sink_gives_a_null_log_with_the_same_methods() -> None:
    log = TickLog.open(tree_name="off")
    assert isinstance(log, NullLog) and log.path is None
    public = [n for n, m in inspect.getmembers(TickLog, inspect.isfunction) if not n.startswith("_")]
    assert {"set_tree", "begin_tick", "end_tick", "close", "image", "depth", "mask", "points2d", "arrows2d",
            "points3d", "mesh3d", "scalar", "text", "tensor", "arms"} <= set(public)
    for name in public:
        assert getattr(NullLog, name) is not getattr(TickLog, name), f"NullLog.{name} must be a no-op override"
        assert inspect.signature(getattr(NullLog, name)) == inspect.signature(getattr(TickLog, name)), name
    run(log, small_tree(), 3, during=lambda k: (log.image("camera/rgb", np.zeros((2, 2, 3), np.uint8)),
                                                 log.arms({"left": np.zeros(6)})))
    log.close()
