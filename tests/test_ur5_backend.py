"""The UR5 backend's safety logic on simulated arms: calibration gate, address guard,
failures mid-motion, clamping, refused paths, dry run, observation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_ur5_support import CAM_INTR, FakeClock, RecordingLog, calibrated_config, write_calibration, write_config

from funnels.robots.base import DualPickPlace, Fling, Home, MotionStatus, PickPlace, make_backend
from funnels.robots.ur5.backend import UR5Backend
from funnels.robots.ur5.calibration import CalibrationError
from funnels.robots.ur5.config import load_config
from funnels.robots.ur5.driver import UnknownAddressError
from funnels.robots.ur5.sim_driver import SimArmDriver

FOLD = DualPickPlace(left=((-0.2, 0.1, 0.01), (-0.1, 0.1, 0.01)), right=((0.2, 0.1, 0.01), (0.1, 0.1, 0.01)))
FLING = Fling(left=(-0.2, 0.0, 0.01), right=(0.2, 0.0, 0.01))


def run(motion, clock: FakeClock, dt: float = 0.02, limit: float = 120.0) -> MotionStatus:
    t_end = clock.t + limit
    while (status := motion.poll()) is MotionStatus.RUNNING:
        assert clock.t < t_end, "motion never finished"
        clock.t += dt
    return status


def moves(driver: SimArmDriver) -> list:
    return [c for c in driver.commands if c[0] in ("move_path", "move_joints", "gripper")]


# ------------------------------------------------------------------ calibration gate
def test_missing_calibration_refuses_to_start(tmp_path: Path) -> None:
    cfg = load_config(write_config(tmp_path))
    with pytest.raises(CalibrationError) as exc:
        UR5Backend(cfg, clock=FakeClock())
    assert "no calibration file" in str(exc.value) and "funnels calibrate" in str(exc.value)


@pytest.mark.parametrize(
    "kw, text",
    [
        ({"camera_rms_mm": 4.5}, "camera calibration residual 4.50 mm exceeds the configured 3.0 mm"),
        ({"arm_rms_mm": 3.2}, "left arm calibration residual 3.20 mm exceeds the configured 3.0 mm"),
        ({"arms": ("left",)}, "no calibration for the right arm"),
        ({"camera": False}, "has no camera calibration"),
        ({"base_offset": {"right": np.array([0.0, 0.12, 0.0])}}, "right arm: calibrated base is 12.0 cm"),
    ],
)
def test_poor_calibration_refuses_to_start(tmp_path: Path, kw: dict, text: str) -> None:
    cfg = load_config(write_config(tmp_path))
    write_calibration(cfg, **kw)
    with pytest.raises(CalibrationError) as exc:
        UR5Backend(cfg, clock=FakeClock())
    assert text in str(exc.value)
    assert str(exc.value).startswith("refusing to start")


def test_calibration_with_another_board_is_refused(tmp_path: Path) -> None:
    cfg = load_config(write_config(tmp_path))
    write_calibration(cfg)
    other = load_config(write_config(tmp_path, edit=lambda d: d["board"].update(squares_x=8), name="other.yaml"))
    with pytest.raises(CalibrationError, match="different board"):
        UR5Backend(other, clock=FakeClock())


def test_camera_with_other_intrinsics_is_refused(tmp_path: Path) -> None:
    from funnels.robots.ur5.camera import DirectorySource, Intrinsics, write_intrinsics

    cfg = calibrated_config(tmp_path)
    k = CAM_INTR.K.copy()
    k[0, 0] += 10
    write_intrinsics(tmp_path / "frames", Intrinsics(k, np.zeros(5), 640, 480))
    with pytest.raises(CalibrationError, match="intrinsics differ"):
        UR5Backend(cfg, clock=FakeClock(), camera=DirectorySource(tmp_path / "frames"))


# --------------------------------------------------------------------- address guard
def test_address_not_in_config_is_refused(tmp_path: Path) -> None:
    cfg = calibrated_config(tmp_path)
    clock = FakeClock()
    from funnels.robots.ur5.driver import AddressGuard

    guard = AddressGuard(cfg.hosts())
    rogue = SimArmDriver("left", "10.0.0.99", limits=cfg.limits.limits(), guard=guard, clock=clock)
    with pytest.raises(UnknownAddressError, match="10.0.0.99"):
        rogue.connect()
    right = SimArmDriver("right", cfg.arms.right.host, limits=cfg.limits.limits(), guard=guard, clock=clock)
    with pytest.raises(UnknownAddressError, match="not an address in the robot config"):
        UR5Backend(cfg, clock=clock, drivers={"left": rogue, "right": right})
    assert not right.connected  # nothing was connected before the refusal


def test_make_backend_builds_the_ur5_backend(tmp_path: Path) -> None:
    cfg = calibrated_config(tmp_path)
    b = make_backend("ur5", {"config": cfg, "clock": FakeClock()})
    try:
        assert isinstance(b, UR5Backend) and b.name == "ur5"
        obs = b.observe()
        assert obs.rgb.shape == (480, 640, 3) and obs.depth.dtype == np.float32
        centre = obs.camera.pixel_to_table(np.array([[320.0, 240.0]]))[0]
        assert np.allclose(centre, [0.0, 0.0, 0.0], atol=1e-9)  # the calibrated top-down camera
    finally:
        b.close()


# ------------------------------------------------------------------------ motions
@pytest.fixture
def sim(tmp_path: Path):
    clock = FakeClock()
    log = RecordingLog()
    b = UR5Backend(calibrated_config(tmp_path), clock=clock, log=log)
    yield b, clock, log
    b.close()


def test_motions_run_to_success_on_simulated_arms(sim) -> None:
    b, clock, log = sim
    for action in (Home(), FOLD, FLING):
        m = b.start(action)
        assert run(m, clock) is MotionStatus.SUCCESS, m.reason
    # The arms ended near home, and the model agrees with the simulated controllers.
    st = b._states()
    for arm in ("left", "right"):
        assert b.model_error(arm, st[arm]) < 0.002
    assert log.arm_calls and set(log.arm_calls[0][0]) == {"left", "right"}
    assert log.arm_calls[0][1] is not None and log.arm_calls[-1][1] is None  # base poses logged once
    grips = [c[1] for c in b.drivers["left"].commands if c[0] == "gripper"]
    assert grips == [True, False, True, False]  # fold: grasp, release; fling: grasp, release


@pytest.mark.parametrize("setting, action", [
    ("fold_carry_profile", DualPickPlace(left=((-0.2, 0.1, 0.01), (-0.2, -0.1, 0.01)),
                                         right=((0.2, 0.1, 0.01), (0.2, -0.1, 0.01)), lift=0.1, speed=0.3)),
    ("pick_place_carry_profile", PickPlace(pick=(-0.2, 0.1, 0.01), place=(-0.2, -0.15, 0.01), lift=0.1)),
], ids=["fold", "pick_place"])
def test_a_cruising_fold_is_one_blended_move_on_the_arms(tmp_path: Path, setting: str, action) -> None:
    """``fold_carry_profile: cruise`` (and ``pick_place_carry_profile`` for one arm)
    samples the held part densely: on the UR5s that is one moveL path per arm from the
    grasp to the release, blended throughout (each blend within half its segments, as the
    controller demands), and it runs."""
    from funnels.robots.plans import PlanConfig
    from funnels.robots.ur5.backend import GripperStep, MoveStep

    clock = FakeClock()
    with UR5Backend(calibrated_config(tmp_path), clock=clock, plan_config=PlanConfig(**{setting: "cruise"})) as b:
        m = b.start(action)
        assert run(m, clock) is MotionStatus.SUCCESS, m.reason
        steps = b.last_steps
        grips = [i for i, s in enumerate(steps) if isinstance(s, GripperStep)]
        between = [s for s in steps[grips[0] + 1:grips[1]] if isinstance(s, MoveStep)]
        assert len(between) == 1  # grasp to release: lift, carry and lower in one move
        held = between[0]
        for wps in held.paths.values():
            assert len(wps) > 20 and all(w.blend > 0 for w in wps[:-1]) and wps[-1].blend == 0.0
        for d in b.drivers.values():
            for c in d.commands:
                if c[0] == "move_path":
                    pos = [np.asarray(w.pose[:3]) for w in c[1]]
                    for k in range(1, len(pos) - 1):
                        assert c[1][k].blend <= 0.5 * min(np.linalg.norm(pos[k] - pos[k - 1]),
                                                          np.linalg.norm(pos[k + 1] - pos[k])) + 1e-12


def test_lost_connection_mid_motion_fails_and_stops_the_other_arm(tmp_path: Path) -> None:
    cfg = calibrated_config(tmp_path, edit=lambda d: d["arms"]["left"]["driver"].update(drop_connection_after=1.5))
    clock = FakeClock()
    with UR5Backend(cfg, clock=clock) as b:
        m = b.start(FOLD)
        assert run(m, clock) is MotionStatus.FAILURE
        assert "left arm: connection to the controller lost" in m.reason and "both arms stopped" in m.reason
        right = b.drivers["right"]
        assert ("stop", None) in right.commands
        t_stop = clock.t
        assert 1.5 <= t_stop < 1.5 + 0.05  # noticed at the first poll after the drop
        clock.t += 3.0
        assert not right.state().moving  # the right arm came to rest after the stop
        # Nothing new is sent after the failure.
        n = len(moves(right))
        clock.t = t_stop + 10
        assert len(moves(right)) == n
        # And the next action is refused while the left arm is unreachable.
        again = b.start(Home())
        assert again.poll() is MotionStatus.FAILURE and "left arm: connection" in again.reason


def test_protective_stop_fails_the_motion(tmp_path: Path) -> None:
    cfg = calibrated_config(tmp_path, edit=lambda d: d["arms"]["right"]["driver"].update(protective_stop_after=1.0))
    clock = FakeClock()
    with UR5Backend(cfg, clock=clock) as b:
        m = b.start(FLING)
        assert run(m, clock) is MotionStatus.FAILURE
        assert "right arm: protective stop" in m.reason
        assert ("stop", None) in b.drivers["left"].commands


def test_a_step_that_takes_too_long_times_out(sim) -> None:
    b, clock, _ = sim
    b.drivers["left"]._step_path = lambda dt: None  # the left arm is stuck: its move never ends
    m = b.start(FOLD)
    status = run(m, clock, dt=0.5, limit=60)
    assert status is MotionStatus.FAILURE and "timed out" in m.reason
    assert ("stop", None) in b.drivers["right"].commands


def test_exception_in_poll_stops_both_arms_and_propagates(sim) -> None:
    b, clock, _ = sim
    m = b.start(FOLD)
    m.poll()
    clock.t += 0.5

    def interrupted():
        raise KeyboardInterrupt

    b.drivers["left"].state = interrupted
    with pytest.raises(KeyboardInterrupt):
        m.poll()
    assert ("stop", None) in b.drivers["right"].commands
    assert m.poll() is MotionStatus.FAILURE


def test_close_and_cancel_stop_both_arms(tmp_path: Path) -> None:
    clock = FakeClock()
    b = UR5Backend(calibrated_config(tmp_path), clock=clock)
    m = b.start(FOLD)
    m.poll()
    clock.t += 0.5
    m.poll()
    m.cancel()
    assert m.poll() is MotionStatus.FAILURE and m.reason == "cancelled"
    for d in b.drivers.values():
        assert ("stop", None) in d.commands
    b.close()
    b.close()  # twice is fine
    for d in b.drivers.values():
        assert d.commands[-1] == ("close", None) and not d.connected
    assert b.start(Home()).poll() is MotionStatus.FAILURE


def test_a_motion_stopped_holding_the_cloth_opens_that_gripper_before_the_next_moves(sim) -> None:
    """A stop leaves the grippers as they were; a gripper closed already would neither
    grasp at the next pick nor let go of what it holds, so the next motion opens it first."""
    b, clock, _ = sim
    m = b.start(FOLD)
    while not b.drivers["left"].state().gripper_closed:
        assert m.poll() is MotionStatus.RUNNING, m.reason
        clock.t += 0.02
    m.cancel()
    assert b.drivers["left"].state().gripper_closed and b.drivers["right"].state().gripper_closed
    n = {a: len(d.commands) for a, d in b.drivers.items()}
    assert run(b.start(Home()), clock) is MotionStatus.SUCCESS
    for arm, d in b.drivers.items():
        new = [c for c in d.commands[n[arm]:] if c[0] in ("move_path", "move_joints", "gripper")]
        assert new[0] == ("gripper", False), (arm, new[:2])
        assert not d.state().gripper_closed
    # With the grippers open, a motion starts with its own first step, nothing added.
    assert not isinstance(b._prepare(FLING), str) and b.start(FLING).steps == b.last_steps
    assert b.last_steps[0] == b._prepare(FLING)[3][0]


def test_speeds_and_accelerations_never_exceed_the_caps(tmp_path: Path) -> None:
    def caps(d: dict) -> None:
        d["limits"].update(tcp_speed=0.2, tcp_acceleration=0.8, joint_speed=0.7)

    clock = FakeClock()
    with UR5Backend(calibrated_config(tmp_path, edit=caps), clock=clock) as b:
        m = b.start(FLING)  # the plan asks for ~1 m/s and >10 m/s^2
        assert run(m, clock, limit=300) is MotionStatus.SUCCESS, m.reason
        for d in b.drivers.values():
            sent = [w for c in d.commands if c[0] == "move_path" for w in c[1]]
            assert sent and max(w.speed for w in sent) <= 0.2 and max(w.acceleration for w in sent) <= 0.8
            assert d.peak_speed <= 0.2 + 1e-9
            assert d.peak_acceleration <= 0.8 + 1e-6
        # Both arms' segments were slowed by the same factor, so they stay in step.
        for step in b.last_steps:
            if hasattr(step, "paths") and len(step.paths) == 2:
                lw, rw = step.paths["left"], step.paths["right"]
                assert np.allclose([w.speed for w in lw], [w.speed for w in rw], rtol=1e-6)


def test_a_refused_path_moves_nothing(sim) -> None:
    b, clock, _ = sim
    before = {a: len(moves(d)) for a, d in b.drivers.items()}
    far = PickPlace(pick=(0.0, 0.95, 0.01), place=(0.0, 0.0, 0.01))  # beyond the workspace and reach
    m = b.start(far)
    assert m.poll() is MotionStatus.FAILURE
    assert m.reason.startswith("refused PickPlace") and ("reach" in m.reason or "workspace" in m.reason)
    clock.t += 5
    assert {a: len(moves(d)) for a, d in b.drivers.items()} == before


@pytest.mark.parametrize("action, reason", [
    (PickPlace(pick=(0.5, 0.6, 0.01), place=(0.3, 0.3, 0.01), arm="left"), "left arm"),  # beyond its reach
    (PickPlace(pick=(-0.2, 0.0, -0.05), place=(-0.1, 0.1, 0.0), arm="left"), "below the table"),
    (DualPickPlace(left=((0.02, 0.0, 0.01), (0.02, 0.1, 0.01)), right=((-0.02, 0.0, 0.01), (-0.02, 0.1, 0.01))),
     "apart"),  # the arms would cross into each other
])
def test_each_kind_of_bad_path_is_refused_with_its_reason(sim, action, reason: str) -> None:
    """Out of reach, below the table, arms into each other (the workspace box: below)."""
    b, clock, _ = sim
    m = b.start(action)
    assert m.poll() is MotionStatus.FAILURE and reason in m.reason and "nothing moved" in m.reason, m.reason
    clock.t += 5
    assert not any(moves(d) for d in b.drivers.values())


def test_check_says_what_start_would_refuse_and_moves_nothing(sim, monkeypatch) -> None:
    """The expert's dry run on the real-robot backend: the reason start would give, nothing
    sent; a feasible action's solution is reused by its start (one IK solve for both)."""
    b, clock, _ = sim
    far = PickPlace(pick=(0.0, 0.95, 0.01), place=(0.0, 0.0, 0.01))
    reason = b.check(far)
    assert reason and reason == b.start(far).reason
    solves = []
    real = b.kin.solve
    monkeypatch.setattr(b.kin, "solve", lambda *a, **k: (solves.append(1), real(*a, **k))[1])
    assert b.check(FOLD) is None and solves == [1]
    assert not any(moves(d) for d in b.drivers.values()) and b._active is None
    m = b.start(FOLD)
    assert solves == [1] and run(m, clock) is MotionStatus.SUCCESS, m.reason
    assert b.check(FOLD) is None and solves == [1, 1]  # the arms moved: solved again
    b.drivers["right"].p = b.drivers["right"].p + np.array([0.0, 0.0, 0.03])
    assert "right controller's TCP is 3.0 cm" in b.check(Home())
    assert "arms.right.tcp_offset" in b.check(Home())  # the field to look at, by name


def test_workspace_box_from_the_config_is_enforced(tmp_path: Path) -> None:
    clock = FakeClock()
    cfg = calibrated_config(tmp_path, edit=lambda d: d["workspace"].update(max=[0.9, 0.8, 0.5]))
    with UR5Backend(cfg, clock=clock) as b:
        m = b.start(FLING)  # lifts to 0.7 m
        assert m.poll() is MotionStatus.FAILURE and "outside the workspace" in m.reason
        assert not any(moves(d) for d in b.drivers.values())


def test_an_arm_without_gripper_cannot_grasp(tmp_path: Path) -> None:
    clock = FakeClock()
    cfg = calibrated_config(tmp_path, edit=lambda d: d["arms"]["left"].update(gripper={"type": "none"}))
    with UR5Backend(cfg, clock=clock) as b:
        m = b.start(FOLD)
        assert m.poll() is MotionStatus.FAILURE and "left gripper" in m.reason
        assert run(b.start(Home()), clock) is MotionStatus.SUCCESS


def test_tcp_offset_mismatch_is_refused_before_moving(sim) -> None:
    b, clock, _ = sim
    b.drivers["right"].p = b.drivers["right"].p + np.array([0.0, 0.0, 0.03])  # controller TCP 3 cm off the model
    m = b.start(Home())
    assert m.poll() is MotionStatus.FAILURE and "right controller's TCP is 3.0 cm" in m.reason


def test_fling_release_fires_in_flight(sim) -> None:
    b, clock, _ = sim
    m = b.start(FLING)
    inflight = [s for s in b.last_steps if getattr(s, "events", None)]
    assert len(inflight) == 1 and inflight[0].events == {"left": [(0, False)], "right": [(0, False)]}
    opened_while_moving = []
    while m.poll() is MotionStatus.RUNNING:
        d = b.drivers["left"]
        if d.commands[-1] == ("gripper", False):
            opened_while_moving.append(d.state().moving)
        clock.t += 0.02
    assert m.poll() is MotionStatus.SUCCESS
    assert opened_while_moving and opened_while_moving[0]


# ------------------------------------------------------------------------- dry run
def test_dry_run_plans_checks_and_logs_but_sends_nothing(tmp_path: Path, monkeypatch) -> None:
    import funnels.robots.ur5.backend as backend_mod

    def no_driver(*a, **k):
        raise AssertionError("a dry run must not make a driver")

    monkeypatch.setattr(backend_mod, "make_driver", no_driver)
    log = RecordingLog()
    b = UR5Backend(calibrated_config(tmp_path), dry_run=True, log=log)
    assert b.drivers == {}
    t0 = b.time()
    m = b.start(FOLD)
    ticks = 0
    while m.poll() is MotionStatus.RUNNING:
        b.advance(0.1)
        ticks += 1
    assert m.poll() is MotionStatus.SUCCESS and ticks > 20
    assert b.time() - t0 >= m.duration
    qs = [c[0]["left"] for c in log.arm_calls]
    assert len(qs) == ticks + 1 and np.ptp(np.array(qs), axis=0).max() > 0.1  # the arm was seen moving
    assert set(log.arm_calls[0][1]) == {"left", "right"}
    # A refused action is refused in a dry run too.
    bad = b.start(PickPlace(pick=(0.0, 0.95, 0.01), place=(0.0, 0.0, 0.01)))
    assert bad.poll() is MotionStatus.FAILURE
    b.close()


# ------------------------------------------------------------------------ compiler
def test_compile_plan_groups_rests_scales_arms_together_and_keeps_events(sim) -> None:
    from funnels.robots.plans import ArmPath, GripperEvent, Plan
    from funnels.robots.ur5.backend import GripperStep, MoveStep, compile_plan

    b, _, _ = sim
    home = b.kin.home_positions()
    left, right = ArmPath(), ArmPath()
    # left: down (smooth), a long move through a waypoint (ease_in then ease_out), back (smooth)
    # right: down, holds still while left passes the waypoint, then a short move, back.
    lp = [home["left"], home["left"] + [0.1, 0, -0.2], home["left"] + [0.25, 0.1, -0.2],
          home["left"] + [0.35, 0.2, -0.2], home["left"]]
    rp = [home["right"], home["right"] + [-0.1, 0, -0.2], home["right"] + [-0.1, 0, -0.2],
          home["right"] + [-0.15, 0, -0.2], home["right"]]
    for path, pts in ((left, lp), (right, rp)):
        for t, p, mode in zip([0.0, 1.0, 1.6, 2.2, 3.2], pts, ["smooth", "smooth", "ease_in", "ease_out", "smooth"]):
            path.add(t, np.asarray(p), mode)
    events = [GripperEvent(1.0, "left", True), GripperEvent(1.0, "right", True),
              GripperEvent(1.6, "left", False), GripperEvent(1.6, "right", False)]
    plan = Plan(Home(), {"left": left, "right": right}, events, 3.2)
    times, paths = plan.sample(0.05)
    q, reason = b.kin.solve(times, paths, b.kin.home_q())
    assert not reason, reason
    lim = b.cfg.limits.limits()
    steps = compile_plan(plan, times, q, b.models, lim, blend_radius=0.02, gripper_times={"left": 0.3, "right": 0.3})
    kinds = [type(s).__name__ for s in steps]
    assert kinds == ["MoveStep", "GripperStep", "MoveStep", "MoveStep"], kinds
    assert steps[1].commands == {"left": True, "right": True}
    through = steps[2]
    assert len(through.paths["left"]) == 2 and through.paths["left"][0].blend == 0.02  # passes through
    assert through.events["left"] == [(0, False)]  # released in flight as it passes
    assert len(through.paths["right"]) == 1 and through.events["right"] == [(-1, False)]  # at rest: at once
    # Every speed within the caps, and in each segment both arms slowed by one factor, so
    # the ratio of their speeds is the ratio of their path lengths.
    for s in steps:
        if isinstance(s, MoveStep):
            for wps in s.paths.values():
                assert all(0 < w.speed <= lim.tcp_speed and 0 < w.acceleration <= lim.tcp_acceleration for w in wps)
    l_down, r_down = steps[0].paths["left"][0], steps[0].paths["right"][0]
    assert l_down.speed == pytest.approx(r_down.speed)  # equal lengths, same factor
    assert not isinstance(steps[-1], GripperStep) and steps[-1].paths["left"][-1].blend == 0.0


def test_an_action_blocked_from_where_a_stopped_motion_left_the_arms_goes_home_first(sim) -> None:
    """As on the sim backend: from the joints a fling stopped at (descending to its
    grasps), a pick&place whose path would bring the arms within the clearance is planned
    via home, not refused."""
    from funnels.robots.plans import plan_action

    b, _, _ = sim
    home = b.kin.home_positions()
    fling = plan_action(Fling(left=(-0.08, 0.15, 0.01), right=(0.08, 0.15, 0.01), height=0.6, direction=(0.0, 1.0),
                              width=0.3), home, home, b.plan_config)
    times, paths = fling.sample(0.05)
    q, reason = b.kin.solve(times, paths, b.kin.home_q())
    assert not reason
    stopped = {a: q[a][int(np.searchsorted(times, 1.7))] for a in q}
    pp = PickPlace(pick=(0.1, 0.1, 0.0), place=(0.0, 0.1, 0.0), lift=0.1, arm="right")
    start = {a: b.kin.arms[a].fk(stopped[a])[0] for a in stopped}
    direct = plan_action(pp, start, home, b.plan_config, arm="right")
    t, p = direct.sample(b.cfg.motion.check_dt)
    assert "the arms would come" in b.kin.solve(t, p, stopped)[1]
    prepared = b._plan_and_solve(pp, "PickPlace", stopped)
    assert not isinstance(prepared, str), prepared
    assert [ph[2] for ph in prepared[0].phases[:2]] == ["recover", "approach"]
    plan, times, q, steps = prepared
    assert steps and times[-1] == pytest.approx(plan.duration)  # compiled for the controllers, recover first
