"""The folding heuristics plan the paper's actions from keypoints, and refuse bad ones."""

from __future__ import annotations

import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from funnels.behaviours import runner
from funnels.behaviours.loader import load_tree
from funnels.robots.base import DualPickPlace, NullBackend
from funnels.skills.fold import FOLD_SPEED, sleeve_fold_targets

# A canonical long-sleeve shirt (m, table frame, top towards +y), sleeves hanging down.
SHIRT = {
    "left_sleeve": [-0.55, -0.25, 0.0], "right_sleeve": [0.55, -0.25, 0.0],
    "left_shoulder": [-0.18, 0.25, 0.0], "right_shoulder": [0.18, 0.25, 0.0],
    "left_waist": [-0.2, -0.3, 0.0], "right_waist": [0.2, -0.3, 0.0],
}


def run(tmp_path: Path, node: str, keypoints: dict, **params) -> tuple[runner.RunResult, NullBackend]:
    path = tmp_path / "t.yaml"
    extra = "".join(f", {k}: {v}" for k, v in params.items())
    path.write_text(textwrap.dedent(f"""
        name: t
        root:
          {node}: {{keypoints: "{{kp}}", look_again: false{extra}}}
    """))
    built = load_tree(path, overrides={"kp": {"points": keypoints}})
    backend = NullBackend()
    return runner.run(built, backend, _Log()), backend


class _Log:
    path = None

    def __getattr__(self, name):
        return lambda *a, **k: None


def test_sleeves_go_to_the_quarter_points_of_the_waist_line(tmp_path: Path) -> None:
    result, backend = run(tmp_path, "fold_sleeves", SHIRT)
    assert result.status == "SUCCESS"
    (action,) = backend.actions
    assert isinstance(action, DualPickPlace)
    assert action.left[0] == pytest.approx(SHIRT["left_sleeve"])
    assert action.right[0] == pytest.approx(SHIRT["right_sleeve"])
    assert action.left[1] == pytest.approx([-0.1, -0.3, 0.0])  # 1/4 of the waist line
    assert action.right[1] == pytest.approx([0.1, -0.3, 0.0])  # 3/4


def test_place_points_stay_within_arm_length_of_the_shoulder() -> None:
    p = {k: np.array(v, float) for k, v in SHIRT.items()}
    p["left_sleeve"] = np.array([-0.3, 0.15, 0.0])  # a short sleeve: 0.16 m long
    p["right_sleeve"] = np.array([0.3, 0.15, 0.0])
    arm = np.linalg.norm(p["left_sleeve"][:2] - p["left_shoulder"][:2])
    left, right = sleeve_fold_targets(p)
    assert np.linalg.norm(left[:2] - p["left_shoulder"][:2]) == pytest.approx(arm)
    assert np.linalg.norm(right[:2] - p["right_shoulder"][:2]) == pytest.approx(arm)
    # pulled back along the line towards the quarter point, not anywhere
    quarter = p["left_waist"] + 0.25 * (p["right_waist"] - p["left_waist"])
    towards = (quarter - p["left_shoulder"])[:2]
    got = (left - p["left_shoulder"])[:2]
    assert towards[0] * got[1] - towards[1] * got[0] == pytest.approx(0.0, abs=1e-9)


def test_fold_half_puts_shoulders_on_waist_corners(tmp_path: Path) -> None:
    result, backend = run(tmp_path, "fold_half", SHIRT)
    assert result.status == "SUCCESS"
    (action,) = backend.actions
    assert action.left == (pytest.approx(tuple(SHIRT["left_shoulder"])), pytest.approx(tuple(SHIRT["left_waist"])))
    assert action.right[1] == pytest.approx(tuple(SHIRT["right_waist"]))


def test_a_mirrored_shirt_is_relabelled_not_refused(tmp_path: Path) -> None:
    mirrored = {k: [-v[0], v[1], v[2]] for k, v in SHIRT.items()}
    result, backend = run(tmp_path, "fold_sleeves", mirrored)
    assert result.status == "SUCCESS"
    (action,) = backend.actions
    assert action.left[0][0] < 0 < action.right[0][0]  # each arm folds the sleeve on its side
    assert action.left[1] == pytest.approx([-0.1, -0.3, 0.0])


def test_crossing_sleeves_are_refused(tmp_path: Path) -> None:
    crossed = dict(SHIRT, left_sleeve=SHIRT["right_sleeve"], right_sleeve=SHIRT["left_sleeve"])
    result, backend = run(tmp_path, "fold_sleeves", crossed)
    assert result.status == "FAILURE"
    assert "left_sleeve/right_sleeve are swapped relative to the others" in result.reason
    assert backend.actions == []


def test_missing_keypoints_are_named(tmp_path: Path) -> None:
    partial = {k: v for k, v in SHIRT.items() if k != "right_waist"}
    result, backend = run(tmp_path, "fold_half", partial)
    assert result.status == "FAILURE"
    assert "needs keypoints right_waist" in result.reason
    assert backend.actions == []


def test_pants_fold_left_leg_onto_right(tmp_path: Path) -> None:
    pants = {"left_waist": [-0.2, 0.3, 0], "right_waist": [0.2, 0.3, 0],
             "left_leg": [-0.15, -0.35, 0], "right_leg": [0.15, -0.35, 0]}
    result, backend = run(tmp_path, "fold_pants", pants)
    assert result.status == "SUCCESS"
    (action,) = backend.actions
    assert action.left == (pytest.approx((-0.2, 0.3, 0.0)), pytest.approx((0.2, 0.3, 0.0)))
    assert action.right == (pytest.approx((-0.15, -0.35, 0.0)), pytest.approx((0.15, -0.35, 0.0)))


def _observation_with_cloth(box: tuple[float, float, float, float], height: float = 0.02):
    """A top-down observation (1 px = 5 mm, 200 px: the table's +-0.5 m) with a grey table
    and one red rectangle of cloth ``height`` thick over ``box`` = (x0, y0, x1, y1) in metres."""
    from funnels.robots.base import CameraModel, Observation

    n, f, cam_z = 200, 400.0, 2.0  # f / cam_z = 200 px per metre
    k = np.array([[f, 0, n / 2], [0, f, n / 2], [0, 0, 1]], dtype=np.float64)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down, image rows towards -y
    pose[2, 3] = cam_z
    camera = CameraModel(k, pose, n, n)
    rgb = np.full((n, n, 3), 128, np.uint8)
    depth = np.full((n, n), cam_z, np.float32)
    (c0, r1), (c1, r0) = np.round(camera.table_to_pixel(np.array([[box[0], box[1], 0], [box[2], box[3], 0]]))).astype(int)
    rgb[r0:r1 + 1, c0:c1 + 1] = (200, 40, 30)
    depth[r0:r1 + 1, c0:c1 + 1] = cam_z - height
    return Observation(rgb=rgb, depth=depth, camera=camera, time=0.0, truth={"table_rgb": (128, 128, 128)})


def test_picks_move_onto_the_cloth_seen_now_or_are_refused() -> None:
    from funnels.behaviours.behaviour import SkillError
    from funnels.skills.fold import grasp_on_cloth

    obs = _observation_with_cloth((-0.2, -0.3, 0.2, 0.1))
    # The left pick lies 5 cm off the cloth's edge (as a shoulder after the sleeve fold);
    # the right one well inside it.
    action = DualPickPlace(left=((-0.25, 0.0, 0.0), (-0.1, -0.2, 0.0)), right=((0.1, 0.0, 0.0), (0.1, -0.2, 0.0)), lift=0.1)
    moved = grasp_on_cloth(action, obs, inset=0.01, max_shift=0.08, who="fold_half")
    left_pick, right_pick = np.array(moved.left[0]), np.array(moved.right[0])
    assert -0.195 <= left_pick[0] <= -0.185  # 1 cm inside the edge at x = -0.2
    assert left_pick[1] == pytest.approx(0.0, abs=0.006)
    assert left_pick[2] == pytest.approx(0.02, abs=1e-3)  # lifted to the cloth's top
    assert right_pick[:2] == pytest.approx([0.1, 0.0], abs=0.003)
    assert moved.left[1] == action.left[1] and moved.right[1] == action.right[1]  # places unchanged
    with pytest.raises(SkillError, match=r"left pick .* 6 cm from the cloth now"):
        grasp_on_cloth(action, obs, inset=0.01, max_shift=0.04, who="fold_half")


def test_places_are_laid_on_top_of_the_cloth_seen_under_them() -> None:
    """A place on cloth ends at the cloth's top (the carried layer is not pushed into the
    stack beneath); one on bare table stays at table height; picks are left alone."""
    from funnels.skills.fold import places_on_cloth

    obs = _observation_with_cloth((-0.2, -0.3, 0.2, 0.1), height=0.05)
    action = DualPickPlace(left=((-0.1, 0.3, 0.01), (-0.1, -0.2, 0.0)), right=((0.1, 0.3, 0.01), (0.3, -0.2, 0.0)),
                           lift=0.1)
    laid = places_on_cloth(action, obs)
    assert laid.left[1] == pytest.approx((-0.1, -0.2, 0.05), abs=1e-3)  # on the 5 cm stack
    assert laid.right[1] == pytest.approx((0.3, -0.2, 0.0), abs=1e-3)  # 10 cm off the cloth: table
    assert laid.left[0] == action.left[0] and laid.right[0] == action.right[0]
    # 5 mm beyond the cloth's edge still lands on it (the release clears the cloth within 1 cm)
    edge = places_on_cloth(DualPickPlace(left=((0, 0.3, 0), (-0.205, -0.2, 0.0)), right=((0.1, 0.3, 0), (0.1, -0.2, 0)),
                                         lift=0.1), obs)
    assert edge.left[1][2] == pytest.approx(0.05, abs=1e-3)
    # Depth holes (a depth camera's invalid pixels read 0) are not taken for cloth at the camera
    for hole in (0.0, np.nan):  # no depth anywhere on the cloth
        blind = places_on_cloth(action, replace(obs, depth=np.where(obs.depth < 2.0, hole, obs.depth)))
        assert blind.left[1] == pytest.approx(action.left[1])


def test_a_folds_speed_sets_its_held_phases_only(tmp_path: Path) -> None:
    """A fold's lift, carry and lower run at the fold skill's ``speed`` (they are most of a
    fold's physics); its free moves, and any pick&place without a speed of its own (the
    expert's drags), keep the backend's speeds."""
    from dataclasses import replace

    from funnels.robots.plans import PlanConfig, plan_action

    start = home = {"left": np.array([-0.3, 0.0, 0.3]), "right": np.array([0.3, 0.0, 0.3])}

    def phases(action, **cfg) -> dict[str, float]:  # three moves from rest to rest: durations scale
        plan = plan_action(action, start, home, PlanConfig(fold_carry_profile="smooth", **cfg))
        return {name: t1 - t0 for t0, t1, name in plan.phases}

    result, backend = run(tmp_path, "fold_half", SHIRT)  # the default speed
    fold = backend.actions[0]
    assert result.status == "SUCCESS" and fold.speed == FOLD_SPEED
    result, backend = run(tmp_path, "fold_half", SHIRT, speed=2 * FOLD_SPEED)
    assert backend.actions[0].speed == 2 * FOLD_SPEED
    slow, fast = phases(fold), phases(backend.actions[0])
    for held in ("lift", "carry", "lower"):
        assert fast[held] == pytest.approx(slow[held] / 2)
    assert fast["approach"] == pytest.approx(slow["approach"])  # free moves: travel_speed
    drag = replace(fold, speed=None)
    assert phases(drag, carry_speed=2 * FOLD_SPEED)["carry"] == pytest.approx(fast["carry"])


def test_a_cruising_fold_holds_the_cloth_shorter_along_the_same_corners() -> None:
    """``fold_carry_profile: cruise``: the held part of a fold is one move through rounded
    corners at the fold's speed, so it takes about 0.7x the time of three moves each from
    rest to rest; it never goes faster than that speed, passes within the blend radius of
    each corner, lets go where the smooth fold does, and keeps its phases in order."""
    from funnels.robots.base import DualPickPlace, SettingError
    from funnels.robots.plans import PlanConfig, plan_action

    start = home = {"left": np.array([-0.3, 0.0, 0.3]), "right": np.array([0.3, 0.0, 0.3])}
    fold = DualPickPlace(left=((-0.2, 0.3, 0.0), (-0.2, -0.25, 0.0)), right=((0.2, 0.3, 0.0), (0.2, -0.25, 0.0)),
                         lift=0.12, speed=0.3)
    smooth = plan_action(fold, start, home, PlanConfig(fold_carry_profile="smooth"))
    cruise = plan_action(fold, start, home, PlanConfig(fold_carry_profile="cruise", fold_carry_blend=0.04))

    def held(plan) -> tuple[float, float]:
        spans = {name: (t0, t1) for t0, t1, name in plan.phases}
        assert [n for _, _, n in plan.phases].index("lift") + 2 == [n for _, _, n in plan.phases].index("lower")
        return spans["lift"][0], spans["lower"][1]

    (s0, s1), (c0, c1) = held(smooth), held(cruise)
    assert 0.6 < (c1 - c0) / (s1 - s0) < 0.8
    ts = np.arange(c0, c1, 1 / 480)
    path = np.array([cruise.positions(t)["left"] for t in ts])
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) * 480
    assert speed.max() <= 0.3 + 1e-6
    for corner in ((-0.2, 0.3, 0.12), (-0.2, -0.25, 0.12)):
        assert np.linalg.norm(path - corner, axis=1).min() < 0.04
    np.testing.assert_allclose(cruise.positions(c1)["left"], smooth.positions(s1)["left"], atol=1e-9)
    release = [e for e in cruise.events if not e.close]
    assert all(abs(e.t - c1) < 1e-9 for e in release)
    with pytest.raises(SettingError, match="'smooth' or 'cruise'"):
        PlanConfig(fold_carry_profile="fast")


def test_a_one_arm_pick_place_cruises_only_when_asked() -> None:
    """``pick_place_carry_profile``: the funnel's one-arm pick&place keeps its three moves
    from rest by default; ``cruise`` holds it shorter, never above the carry speed, and lets
    go at the same point; the fold's setting does not change it."""
    from funnels.robots.base import PickPlace, SettingError
    from funnels.robots.plans import PlanConfig, plan_action

    start = home = {"left": np.array([-0.3, 0.0, 0.3]), "right": np.array([0.3, 0.0, 0.3])}
    pp = PickPlace(pick=(-0.1, 0.2, 0.0), place=(-0.1, -0.1, 0.0), lift=0.1)

    def held(cfg: PlanConfig) -> tuple[object, float, float]:
        plan = plan_action(pp, start, home, cfg, arm="left")
        spans = {name: (t0, t1) for t0, t1, name in plan.phases}
        return plan, spans["lift"][0], spans["lower"][1]

    _, d0, d1 = held(PlanConfig(fold_carry_profile="cruise"))
    smooth, s0, s1 = held(PlanConfig(fold_carry_profile="smooth"))
    assert d1 - d0 == pytest.approx(s1 - s0)  # the fold's profile is not the pick&place's
    cruise, c0, c1 = held(PlanConfig(pick_place_carry_profile="cruise"))
    assert 0.6 < (c1 - c0) / (s1 - s0) < 0.85
    ts = np.arange(c0, c1, 1 / 480)
    path = np.array([cruise.positions(t)["left"] for t in ts])
    assert (np.linalg.norm(np.diff(path, axis=0), axis=1) * 480).max() <= PlanConfig().carry_speed + 1e-6
    np.testing.assert_allclose(cruise.positions(c1)["left"], smooth.positions(s1)["left"], atol=1e-9)
    with pytest.raises(SettingError, match="'smooth' or 'cruise'") as refused:
        PlanConfig(pick_place_carry_profile="fast")
    assert refused.value.path == ("pick_place_carry_profile",)  # the config file's line is found by it
