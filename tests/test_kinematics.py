"""UR5 kinematics: IK accuracy, reach limits, clearance between the arms."""

from __future__ import annotations

import numpy as np

from funnels.robots.kinematics import DualArm, arm_clearance, segment_distance


def test_ik_reaches_table_points_top_down() -> None:
    kin = DualArm()
    for arm, pt in [("left", (-0.3, 0.2, 0.02)), ("right", (0.2, -0.3, 0.0)), ("left", (0.0, 0.0, 0.3))]:
        res, reason = kin.arms[arm].check_point(np.array(pt))
        assert reason == ""
        pos, rot = kin.arms[arm].fk(res.q)
        assert np.linalg.norm(pos - pt) < 1e-3
        assert -rot[2, 2] > np.cos(np.radians(10))  # tool points down


def test_unreachable_points_have_reasons() -> None:
    kin = DualArm()
    ok, reason = kin.reachable("left", (0.5, 0.6, 0.0))
    assert not ok and "left arm" in reason
    ok, reason = kin.reachable("right", (0.0, 2.0, 0.0))
    assert not ok and "workspace" in reason


def test_segment_distance() -> None:
    p = np.array
    assert abs(segment_distance(p([0, 0, 0.0]), p([1, 0, 0.0]), p([0.5, 1, 0.0]), p([0.5, 2, 0.0])) - 1.0) < 1e-12
    assert segment_distance(p([0, 0, 0.0]), p([1, 0, 0.0]), p([0.5, -1, 0.0]), p([0.5, 1, 0.0])) < 1e-12


def test_arms_crossing_violates_clearance() -> None:
    kin = DualArm()
    times = np.array([0.0, 0.5])
    # Both grippers at nearly the same spot: the arms must collide.
    paths = {"left": np.array([[-0.1, 0.0, 0.2], [0.02, 0.0, 0.2]]),
             "right": np.array([[0.1, 0.0, 0.2], [-0.02, 0.0, 0.2]])}
    _, reason = kin.solve(times, paths, kin.home_q())
    assert "apart" in reason
    home = kin.home_positions()
    pa = kin.arms["left"].link_points(kin.arms["left"].home_q)
    pb = kin.arms["right"].link_points(kin.arms["right"].home_q)
    assert arm_clearance(pa, pb, 0.05) > 0.1 and home["left"][0] < 0 < home["right"][0]


def test_a_plan_via_home_goes_home_first_then_runs_the_action_as_planned_from_home() -> None:
    from funnels.robots.base import PickPlace
    from funnels.robots.plans import PlanConfig, plan_action

    kin, cfg = DualArm(), PlanConfig()
    home = kin.home_positions()
    start = {a: home[a] + np.array([0.3 if a == "left" else -0.3, 0.1, -0.2]) for a in home}
    pp = PickPlace(pick=(0.1, 0.1, 0.0), place=(0.0, 0.1, 0.0), lift=0.1, arm="right")
    from_home = plan_action(pp, home, home, cfg, arm="right")
    via = plan_action(pp, start, home, cfg, arm="right", via_home=True)
    t0, t1, name = via.phases[0]
    assert (t0, name) == (0.0, "recover") and via.duration == from_home.duration + t1
    for a in home:
        np.testing.assert_allclose(via.paths[a].at(0.0), start[a])
        np.testing.assert_allclose(via.paths[a].at(t1), home[a])
        for t in np.linspace(0.0, from_home.duration, 17):
            np.testing.assert_allclose(via.paths[a].at(t1 + t), from_home.paths[a].at(t), atol=1e-9)
    assert [(e.arm, e.close, round(e.t - t1, 9)) for e in via.events] == \
        [(e.arm, e.close, round(e.t, 9)) for e in from_home.events]
    assert [p[2] for p in via.phases[1:]] == [p[2] for p in from_home.phases]
