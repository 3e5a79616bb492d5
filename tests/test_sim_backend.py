"""The pybullet backend: loading, task files, primitives, refusals, cancel, faults, camera.

Sizes are chosen so the whole file runs in about two minutes on 2 cores: short settles
and a smaller mesh where the test is about bookkeeping, the full mesh where it is about
physics.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from funnels.robots.base import (Backend, DualPickPlace, Fling, Home, IronStroke, MotionStatus, PickPlace, Pose2D,
                                 SettingError, make_backend)
from funnels.robots.plans import plan_action
from funnels.robots.sim.backend import SimBackend
from funnels.robots.sim.camera import cloth_mask_from_rgb
from funnels.robots.sim.garments import CATEGORIES, make_garment
from funnels.robots.sim.primitives import ClothMonitor, FaultLimits
from funnels.robots.sim.tasks import GenerationConfig, load_tasks, make_task, save_tasks
from funnels.robots.sim.world import SimWorld, rest_edge_lengths

DATA = Path(__file__).parent / "data"

pytestmark = pytest.mark.slow
CHEAP = GenerationConfig(settle_time=0.3, min_settle=0.1, lift_range=(0.5, 0.7), drag_range=(0.5, 0.6),
                         hang_time=0.05)


def run(motion, max_ticks: int = 400) -> MotionStatus:
    for _ in range(max_ticks):
        status = motion.poll()
        if status is not MotionStatus.RUNNING:
            return status
    raise AssertionError("motion did not end")


@pytest.fixture(scope="module")
def backend():
    b = SimBackend(image_size=128, generation=GenerationConfig(settle_time=0.5))
    yield b
    b.close()


@pytest.fixture(scope="module")
def canonical_shirt(backend):
    """The settled canonical shirt, made once: a reset puts back its stored positions."""
    return make_task("shirt", "canonical", 0, 0, world=backend.world)


@pytest.fixture(scope="module")
def small_backend():
    """A 240-vertex shirt, for tests about bookkeeping rather than cloth physics (a fold on
    it costs half the full mesh's time)."""
    b = SimBackend(image_size=64, vertex_budget=240)
    yield b, make_task("shirt", "canonical", 0, 0, world=b.world, vertex_budget=240)
    b.close()


def slide_off_the_table(sim: SimBackend) -> np.ndarray:
    """Mid-motion, the cloth slides off the table: the states the monitor kept already hang
    past the edge, and now it is gone. Returns where it was."""
    start = sim.world.vertices()
    edge = sim.world.config.table_half[0] + sim.fault_limits.off_table
    hanging = start + (edge + 0.01 - start[:, 0].max(), 0.0, 0.0)
    sim.monitor.last_good, sim.monitor._newer_good = hanging, hanging.copy()
    sim.world.set_vertices(start + (2.0, 0.0, 0.0))
    sim.monitor.settled = False
    return start


def short_fold(backend: SimBackend) -> PickPlace:
    """The left waist corner 5 cm outwards, 5 cm up: the shortest pick&place with a retreat."""
    waist = backend.observe().truth["keypoints"]["left_waist"]
    return PickPlace(pick=tuple(waist), place=(waist[0] - 0.05, waist[1], 0.0), lift=0.05)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_every_category_loads_and_settles_without_blow_up() -> None:
    """10 instances per category, 0.05 s of settling each (the cheap settle)."""
    world = SimWorld()
    try:
        for category in CATEGORIES:
            for seed in range(10):
                g = make_garment(category, seed)
                world.load(g)
                edges, rest = rest_edge_lengths(g)
                v0 = world.vertices()
                for _ in range(12):
                    world.step()
                v = world.vertices()
                assert np.all(np.isfinite(v)), (category, seed)
                assert np.abs(v - v0).max() < 0.05, (category, seed)
                stretch = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1) / rest
                assert stretch.max() < FaultLimits().max_stretch, (category, seed, stretch.max())
    finally:
        world.close()


def test_loading_garments_leaves_no_file_behind(tmp_path, monkeypatch) -> None:
    """pybullet reads a soft body from a file; a killed worker must not leave it in /tmp."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    world = SimWorld()
    try:
        for g in (make_garment("shirt", 0), make_garment("shirt", 0), make_garment("pants", 1)):
            world.load(g)
            assert world.vertices().shape[0] == g.n_vertices
            assert list(tmp_path.iterdir()) == []
    finally:
        world.close()


def test_tasks_reset_to_exactly_the_stored_positions(tmp_path) -> None:
    world = SimWorld()
    tasks = [make_task(c, kind, 0, 5, world=world, vertex_budget=240, gen=CHEAP)
             for c in CATEGORIES for kind in ("hard", "easy")]
    world.close()
    path = save_tasks(tasks, tmp_path / "not" / "yet" / "tasks.npz")  # folders made, no temp file left
    assert list(path.parent.iterdir()) == [path]
    loaded = load_tasks(path)
    assert [t.kind for t in loaded] == [t.kind for t in tasks]
    b = SimBackend(image_size=64)
    try:
        for t, lt in zip(tasks, loaded):
            assert (lt.category, lt.instance_seed, lt.split, lt.params) == (t.category, t.instance_seed, t.split, t.params)
            b.reset(lt)
            np.testing.assert_array_equal(b.world.vertices(), t.vertices)
            np.testing.assert_array_equal(b.observe().truth["goal_vertices"], t.goal_vertices())
    finally:
        b.close()


def test_a_vertex_left_inside_the_table_is_put_on_it_and_the_cloth_stays_calm() -> None:
    """A state the solver left with a vertex 1.9 cm inside the table (fold table task 26,
    where every action from it then failed): with ``lift_out_of_solids``, loaded, that
    vertex lies on the table top and the first physics step moves nothing far (without,
    it threw vertices 0.2-0.5 m)."""
    task = load_tasks(DATA / "sunk_vertex_shirt.npz")[0]
    assert task.vertices[:, 2].min() < -0.015
    b = SimBackend(image_size=64, world={"lift_out_of_solids": True})
    try:
        b.reset(task)
        before = b.world.vertices()
        assert before[:, 2].min() >= 0.0
        moved = np.flatnonzero(np.any(before != task.vertices, axis=1))
        assert moved.size and np.all(task.vertices[moved, 2] < 0.0)  # only what was inside moved
        b.world.step()
        assert np.linalg.norm(b.world.vertices() - before, axis=1).max() < 0.05
    finally:
        b.close()


def test_a_fault_before_any_grasp_goes_on_with_the_sunk_vertices_lifted() -> None:
    """The same state rebuilt as it was (settings as default): its first physics step throws
    vertices, and before this every action from it was refused (task 26: all 9). A fault
    before the plan touches the cloth now lifts what is inside the table and goes on."""
    task = load_tasks(DATA / "sunk_vertex_shirt.npz")[0]
    b = SimBackend(image_size=64)
    try:
        b.reset(task)
        faulted = 0
        for _ in range(3):
            b.restore_state(task.vertices)
            m = b.start(Home())
            while m.poll() is MotionStatus.RUNNING:
                pass
            assert m.poll() is MotionStatus.SUCCESS, m.reason
            recovered = b.last_motion_info["recovered"]
            faulted += bool(recovered)
            assert all("before any grasp" in r and "lifted onto it" in r for r in recovered)
            assert b.world.vertices()[:, 2].min() > -0.005
        assert faulted  # the state is the bad one: its rebuilt world faults (3 of 3 here)
    finally:
        b.close()


def test_backend_protocol_and_defaults(backend: SimBackend, canonical_shirt) -> None:
    assert isinstance(backend, Backend)
    assert make_backend("sim", {"image_size": 32}).name == "sim"
    backend.reset(canonical_shirt)
    obs = backend.observe()
    t = obs.truth
    n = len(t["vertices"])
    assert obs.rgb.shape == (128, 128, 3) and obs.depth.shape == (128, 128)
    assert t["goal_vertices"].shape == (n, 3) and t["mirror_index"].shape == (n,)
    assert set(t["keypoints"]) >= {"left_sleeve", "right_shoulder", "left_waist"}
    assert t["category"] == "shirt" and len(t["canonical_size"]) == 2
    # The settled canonical shirt is its own goal.
    assert iou(t["mask"], t["goal_mask"]) > 0.95
    # Pixel <-> table mapping agrees with the rendering: the cloth's centre lands on cloth.
    centre = obs.camera.table_to_pixel(t["vertices"].mean(0, keepdims=True))[0]
    assert t["mask"][int(centre[1]), int(centre[0])]
    back = obs.camera.pixel_to_table(centre[None], obs.depth)[0]
    assert np.linalg.norm(back[:2] - t["vertices"].mean(0)[:2]) < 0.02


def test_camera_mask_from_rgb_matches_the_true_mask(backend: SimBackend) -> None:
    backend.reset(make_task("pants", "easy", 1, 3, world=backend.world, gen=CHEAP))
    # At the camera's 480 px the two agree to 0.98-0.99; at 128 px the renderers' different
    # edge rasterisation is a larger share of the pants' thin legs (0.934-0.965 measured: the
    # generated pose depends on what the process simulated before, see docs/sim.md).
    for size, least in ((480, 0.95), (128, 0.92)):
        obs = backend.observe(size)
        assert iou(cloth_mask_from_rgb(obs.rgb), obs.truth["mask"]) >= least, size


def test_pick_place_moves_the_picked_vertex_to_the_place_point(backend: SimBackend, canonical_shirt) -> None:
    backend.reset(canonical_shirt)
    obs = backend.observe()
    i = obs.truth["keypoint_ids"]["right_sleeve"]
    pick = obs.truth["vertices"][i]
    place = pick + np.array([0.0, -0.15, 0.0])
    m = backend.start(PickPlace(pick=tuple(pick), place=tuple(place), lift=0.1))
    assert run(m) is MotionStatus.SUCCESS, m.reason
    after = backend.observe().truth["vertices"][i]
    assert np.linalg.norm(after[:2] - place[:2]) < 0.03
    # The motion reports how far the let-go cloth rests from the release (the fold table's
    # place_error): the grasped vertices' centre, here the sleeve end and its neighbours.
    (arm, error), = backend.last_motion_info["place_error"].items()
    assert arm in ("left", "right") and 0.0 <= error < 0.03


def test_unreachable_action_fails_and_nothing_moves(backend: SimBackend, canonical_shirt) -> None:
    backend.reset(canonical_shirt)
    v0, t0 = backend.world.vertices(), backend.time()
    m = backend.start(PickPlace(pick=(0.0, 0.2, 0.0), place=(0.0, 0.79, 0.0)))
    assert m.poll() is MotionStatus.FAILURE
    assert "reach" in m.reason or "workspace" in m.reason, m.reason
    m = backend.start(Fling(left=(0.1, 0.0, 0.0), right=(-0.1, 0.0, 0.0), place=(0.0, 0.7)))
    assert m.poll() is MotionStatus.FAILURE and m.reason
    np.testing.assert_array_equal(backend.world.vertices(), v0)
    assert backend.time() == t0


def test_dry_run_says_what_start_would_and_moves_nothing(backend: SimBackend, canonical_shirt, monkeypatch) -> None:
    backend.reset(canonical_shirt)
    v0, t0 = backend.world.vertices(), backend.time()
    far = PickPlace(pick=(0.0, 0.2, 0.0), place=(0.0, 0.79, 0.0))
    assert "reach" in backend.check(far) or "workspace" in backend.check(far)
    near = PickPlace(pick=tuple(v0[0]), place=(float(v0[0, 0]), float(v0[0, 1]) - 0.05, 0.0))
    assert backend.check(near) is None
    np.testing.assert_array_equal(backend.world.vertices(), v0)
    assert backend.time() == t0
    solves = []
    solve = backend.kin.solve
    monkeypatch.setattr(backend.kin, "solve", lambda *a, **k: (solves.append(1), solve(*a, **k))[1])
    motion = backend.start(near)
    assert motion.poll() is MotionStatus.RUNNING and solves == []  # the checked plan is the one started
    motion.cancel()
    backend.world.set_vertices(v0 + np.array([0.0, 0.01, 0.0]))
    assert backend.check(near) is None and solves  # another state: solved again


def test_a_pick_place_starts_from_the_cloth_at_rest(backend: SimBackend, canonical_shirt, monkeypatch) -> None:
    """The world is rebuilt around the cloth where it lies (zero velocities) before a
    pick&place, not before a fling, and not when switched off."""
    backend.reset(canonical_shirt)
    v0 = backend.world.vertices()
    loads = []
    load = backend.world.load
    monkeypatch.setattr(backend.world, "load", lambda *a, **k: (loads.append(a[1].copy()), load(*a, **k))[1])
    near = PickPlace(pick=tuple(v0[0]), place=(float(v0[0, 0]), float(v0[0, 1]) - 0.05, 0.0))
    for rest in (True, False):
        backend.rest_before_pick_place = rest
        loads.clear()
        motion = backend.start(near)
        assert motion.poll() is MotionStatus.RUNNING
        assert len(loads) == int(rest), rest
        if rest:
            np.testing.assert_array_equal(loads[0], v0)  # where it lay
        motion.cancel()
        backend.reset(canonical_shirt)
    backend.rest_before_pick_place = True
    loads.clear()
    ids = backend.observe().truth["keypoint_ids"]
    shoulders = [tuple(v0[ids[k]]) for k in ("left_shoulder", "right_shoulder")]
    fling = backend.start(Fling(left=min(shoulders), right=max(shoulders), place=(0.0, 0.0)))
    assert fling.poll() is MotionStatus.RUNNING and loads == []
    fling.cancel()


def test_expert_flings_only_what_the_arms_can_do(backend: SimBackend) -> None:
    """A crumpled shirt pushed 40 cm to the right: the aligned fling's left grasp is out of
    the left arm's reach. With the backend's dry run, the expert offers only what it
    accepts, and when no fling is doable it drags the shirt back first (the crumple, made
    by physics, depends on what ran before in the process: some push leaves a fling doable)."""
    from funnels.skills.policies.expert import ExpertPolicy

    backend.reset(make_task("shirt", "hard", 100, 0, world=backend.world, gen=CHEAP))
    v = backend.world.vertices()
    backend.world.set_vertices(v + np.array([0.4, 0.0, 0.0]))
    obs = backend.observe()
    blind = ExpertPolicy().act(obs, Pose2D())
    assert isinstance(blind, Fling) and "cannot reach" in backend.check(blind)
    offered = ExpertPolicy().act(obs, Pose2D(), feasible=backend.check)
    assert backend.check(offered) is None and offered != blind
    expert = ExpertPolicy()
    no_fling = lambda a: "cannot reach" if isinstance(a, Fling) else backend.check(a)  # noqa: E731
    action = expert.act(obs, Pose2D(), feasible=no_fling)
    assert isinstance(action, PickPlace) and expert.last_info["why"] == "recentre"
    assert backend.check(action) is None
    assert action.place[0] < action.pick[0] - 0.2  # towards the target at the centre
    centred = ExpertPolicy().act(backend.observe(), Pose2D(), feasible=backend.check, primitives=("fling",))
    assert isinstance(centred, Fling)  # fling only: no recentring, the backend will say why


def test_expert_passes_over_corrections_the_arms_cannot_do(backend: SimBackend, canonical_shirt) -> None:
    """A flat shirt 6 cm off its target: the expert's correction is a two-arm drag; when
    the dry run refuses every drag, it tries three grasps, then offers something else."""
    from funnels.skills.policies.expert import ExpertPolicy

    backend.reset(canonical_shirt)
    backend.world.set_vertices(backend.world.vertices() + np.array([0.06, 0.0, 0.0]))
    obs = backend.observe()
    assert isinstance(ExpertPolicy().act(obs, Pose2D()), DualPickPlace)
    asked = []
    no_drags = lambda a: (asked.append(a), "no" if isinstance(a, DualPickPlace) else None)[1]  # noqa: E731
    action = ExpertPolicy().act(obs, Pose2D(), feasible=no_drags)
    assert not isinstance(action, DualPickPlace)
    drags = [a for a in asked if isinstance(a, DualPickPlace)]
    assert len(drags) == 3 and len({a.left for a in drags}) == 3  # three different grasps, each asked once
    assert asked[-1] == action


def test_expert_flings_when_no_correction_passes_the_dry_run(backend: SimBackend, canonical_shirt) -> None:
    """Every pick&place and drag refused by the dry run: once its checks are spent, the
    expert flings (a refused action counts towards the funnel's end, a fling does not);
    with pick&place only, it offers the next correction unchecked, for the backend to refuse."""
    from funnels.skills.policies.expert import ExpertPolicy

    backend.reset(canonical_shirt)
    v = backend.world.vertices()
    v[v[:, 0] < np.quantile(v[:, 0], 0.2), 1] += 0.1  # a sleeve out of place: pick&places first
    backend.world.set_vertices(v)
    obs = backend.observe()
    asked = []
    flings_only = lambda a: (asked.append(a), None if isinstance(a, Fling) else "no")[1]  # noqa: E731
    expert = ExpertPolicy(max_correction_checks=4)
    action = expert.act(obs, Pose2D(), feasible=flings_only)
    assert isinstance(action, Fling) and expert.last_info["why"] == "no feasible correction"
    assert sum(not isinstance(a, Fling) for a in asked) == 4  # the whole budget, no more
    asked.clear()
    offered = expert.act(obs, Pose2D(), feasible=flings_only, primitives=("pick_place",))
    assert not isinstance(offered, Fling) and len(asked) == 4 and offered not in asked


def test_expert_does_not_offer_the_refused_pick_place_again_next_door(backend: SimBackend, canonical_shirt) -> None:
    """After a pick&place is refused (the cloth is back where that action found it), the
    expert's next correction picks away from it, not the neighbouring vertex of the same
    misplaced sleeve end, which would be dragged to the neighbouring goal and fail the same
    way (before: 1-4 cm from the refused pick)."""
    from funnels.skills.policies.expert import ExpertPolicy

    backend.reset(canonical_shirt)
    v = backend.world.vertices()
    end = np.asarray(backend.observe().truth["keypoints"]["left_sleeve"])
    v[np.linalg.norm(v[:, :2] - end[:2], axis=1) < 0.08, 1] += 0.12  # the sleeve end out of place
    backend.world.set_vertices(v)
    obs = backend.observe()
    expert = ExpertPolicy()
    refused = [expert.act(obs, Pose2D(), primitives=("pick_place",))]
    for _ in range(2):  # as the funnel does: refusals pile up until an action runs (3 end it)
        action = expert.act(obs, Pose2D(), primitives=("pick_place",), refused=refused)
        assert isinstance(action, PickPlace)
        assert min(np.linalg.norm(np.subtract(action.pick, a.pick)) for a in refused) >= expert.refused_radius
        refused.append(action)


def test_a_seed_whose_garment_blows_up_at_generation_gets_the_next_instance(monkeypatch) -> None:
    """A reset from the seed skips a garment instance whose every drop blows up (the ironing
    scene's seed 7 did: the tree crashed at reset_garment), with a warning, as generate_tasks does."""
    import funnels.robots.sim.backend as sim_backend
    from funnels.robots.sim.garments import seeds_for_split
    from funnels.robots.sim.tasks import BlowUp

    real = sim_backend.make_task
    first = seeds_for_split("shirt", "test", 2, start=3 * 1000)  # the seed's first two test-split garments

    def blows_up_once(category, kind, inst, *args, **kwargs):
        if inst == first[0]:
            raise BlowUp("task generation blew up 3 times (vertex speed 87.9 m/s)")
        return real(category, kind, inst, *args, **kwargs)

    monkeypatch.setattr(sim_backend, "make_task", blows_up_once)
    b = SimBackend(image_size=64, vertex_budget=240, seed=3, split="test", generation=CHEAP)
    try:
        with pytest.warns(UserWarning, match=f"instance {first[0]} skipped: task generation blew up"):
            b.reset()
        assert b.task.instance_seed == first[1] and b.task.split == "test"
    finally:
        b.close()


def test_nested_settings_from_a_tree_file_reach_the_world() -> None:
    b = SimBackend(world={"material": {"friction": 0.3}, "table_friction": 0.9})
    try:
        assert b.world.config.material.friction == 0.3 and b.world.config.table_friction == 0.9
    finally:
        b.close()
    with pytest.raises(SettingError, match="'world.material' has no setting 'frictoin'") as refused:
        SimBackend(world={"material": {"frictoin": 0.3}})
    assert refused.value.path == ("world", "material", "frictoin") and "friction" in refused.value.known


def test_an_action_blocked_from_where_a_stopped_motion_left_the_arms_goes_home_first(backend: SimBackend,
                                                                                       canonical_shirt) -> None:
    """A motion that fails part-way leaves the arms where it stopped; a pick&place whose
    path from there brings its arm within the clearance of the other is planned via home
    (phase "recover"), not refused (the same correction was refused until the funnel gave up)."""
    backend.reset(canonical_shirt)
    m = backend.start(Fling(left=(-0.08, 0.15, 0.01), right=(0.08, 0.15, 0.01), height=0.6, direction=(0.0, 1.0)))
    while m.t < 1.7:  # descending to the grasps
        assert m.poll() is MotionStatus.RUNNING, m.reason
    m.cancel()
    pp = PickPlace(pick=(0.1, 0.1, 0.0), place=(0.0, 0.1, 0.0), lift=0.1, arm="right")
    home = backend.kin.home_positions()
    direct = plan_action(pp, backend._ee, home, backend.plan_config, arm="right")
    times, paths = direct.sample(backend.plan_sample)
    assert "the arms would come" in backend.kin.solve(times, paths, backend._q)[1]  # blocked from there
    assert backend.check(pp) is None
    motion = backend.start(pp)
    assert motion.plan.phases[0][2] == "recover" and motion.plan.phases[1][2] == "approach"
    assert run(motion) is MotionStatus.SUCCESS, motion.reason
    picked = backend.start(pp)  # from home now: planned directly
    assert picked.plan.phases[0][2] == "approach"
    picked.cancel()


def test_cancelled_fling_leaves_a_valid_state(backend: SimBackend, canonical_shirt) -> None:
    backend.reset(canonical_shirt)
    kp = backend.observe().truth["keypoints"]
    m = backend.start(Fling(left=tuple(kp["left_shoulder"]), right=tuple(kp["right_shoulder"]),
                            direction=(0.0, -1.0), place=(0.0, 0.15)))
    for _ in range(20):  # 2 s: mid-lift, cloth in the air
        assert m.poll() is MotionStatus.RUNNING, m.reason
    assert backend.world.holding()
    m.cancel()
    assert m.poll() is MotionStatus.FAILURE and "cancelled" in m.reason
    assert not backend.world.holding()
    backend.advance(0.5)  # it falls
    v = backend.observe().truth["vertices"]
    assert np.all(np.isfinite(v)) and v[:, 2].max() < 0.6
    home = backend.start(Home())
    assert run(home) is MotionStatus.SUCCESS, home.reason


def test_blow_up_is_detected_and_the_last_good_state_restored(backend: SimBackend, canonical_shirt) -> None:
    backend.reset(canonical_shirt)
    kp = backend.observe().truth["keypoints"]
    m = backend.start(PickPlace(pick=tuple(kp["left_waist"]), place=(-0.1, -0.1, 0.0), lift=0.1))
    while m.plan.phase_at(m.t) != "carry":  # lifted
        assert m.poll() is MotionStatus.RUNNING, m.reason
    good = backend.monitor.last_good.copy()
    bad = backend.world.vertices()
    bad[5] += (0.0, 0.0, 3.0)  # a vertex thrown 3 m in one step, as in a blow-up
    backend.world.set_vertices(bad)
    assert run(m) is MotionStatus.FAILURE
    assert "blew up" in m.reason and "restored" in m.reason
    assert not backend.world.holding()
    # The last good state, let fall to rest before the refusal is reported: the next
    # observation shows cloth on the table, not cloth in the air.
    v = backend.observe().truth["vertices"]
    assert backend.monitor.settled
    assert good[:, 2].max() > 0.1 and v[:, 2].max() < good[:, 2].max() - 0.03
    np.testing.assert_allclose(v[:, :2].mean(axis=0), good[:, :2].mean(axis=0), atol=0.03)


def test_a_cloth_restored_in_the_air_falls_to_rest(backend: SimBackend, canonical_shirt) -> None:
    """A restored state starts at rest; its monitor must not call it settled before it has
    fallen (it did after one step, and physics stopped with the cloth 19 cm up)."""
    backend.reset(canonical_shirt)
    flat = backend.world.vertices()
    backend.restore_state(flat + (0.0, 0.0, 0.2))
    backend.world.step()
    backend.monitor.after_step(backend.world.vertices())
    assert not backend.monitor.settled
    waited = backend.let_cloth_settle(3.0)
    assert backend.monitor.settled and 0.2 < waited < 3.0
    v = backend.world.vertices()
    assert abs(v[:, 2].mean() - flat[:, 2].mean()) < 0.02
    assert backend.let_cloth_settle(3.0) == 0.0  # at rest: nothing to step


def test_cloth_off_the_table_puts_it_back_where_the_action_found_it(small_backend) -> None:
    """Cloth sliding off the table fails the action and undoes it whole: restoring the last
    good state left it at the edge, and every later action failed at its first step."""
    backend, task = small_backend
    backend.reset(task)
    before = backend.observe().truth["vertices"]
    m = backend.start(short_fold(backend))
    m.poll()  # on its way to the grasp, nothing held
    slide_off_the_table(backend)
    assert run(m) is MotionStatus.FAILURE
    assert "left the table" in m.reason and "put back where the action found it" in m.reason, m.reason
    np.testing.assert_allclose(backend.world.vertices(), before, atol=1e-5)
    np.testing.assert_allclose(backend.monitor.last_good, before, atol=1e-5)  # the monitor starts over there
    assert not backend.world.holding()
    again = backend.start(short_fold(backend))
    assert run(again) is MotionStatus.SUCCESS, again.reason  # the next action is not doomed


def test_blow_up_after_the_release_is_undone_and_the_motion_goes_on(small_backend) -> None:
    """Folds blow up in their retreat (the stacked layers, not the action): once nothing is
    held, the last good state comes back and the motion ends as it would have."""
    backend, task = small_backend
    kept = backend.fault_limits.recoveries_after_release
    try:
        # A vertex thrown 3 m up is a blow-up; the whole cloth pushed 2 m sideways is cloth
        # off the table, which no recovery forgives (the fold may have dragged it off).
        for recoveries, throw, expected in ((1, (0.0, 0.0, 3.0), MotionStatus.SUCCESS),
                                            (0, (0.0, 0.0, 3.0), MotionStatus.FAILURE),
                                            (1, (2.0, 0.0, 0.0), MotionStatus.FAILURE)):
            backend.fault_limits.recoveries_after_release = recoveries
            backend.reset(task)
            m = backend.start(short_fold(backend))
            while m.plan.phase_at(m.t) != "retreat":
                assert m.poll() is MotionStatus.RUNNING, m.reason
            bad = backend.world.vertices()
            bad[5 if throw[2] else slice(None)] += throw
            backend.world.set_vertices(bad)
            backend.monitor.settled = False  # the cloth is still moving after the release
            assert run(m) is expected, m.reason
            v = backend.world.vertices()
            assert np.all(v[:, 2] < 0.5) and np.all(np.abs(v[:, :2]) < 1.0)  # the thrown cloth is back
            if expected is MotionStatus.SUCCESS:
                assert len(backend.last_motion_info["recovered"]) == 1
                assert "retreat" in backend.last_motion_info["recovered"][0]
            else:
                assert ("blew up" if throw[2] else "left the table") in m.reason, m.reason
    finally:
        backend.fault_limits.recoveries_after_release = kept


def test_folds_step_physics_at_the_finer_time_step(small_backend, monkeypatch) -> None:
    """Two-arm pick&places (the folds) run at time_step / dual_pick_place_substeps (four-layer
    folds blew up at 1/240 s); one-arm pick&places and flings at the world's time step."""
    import pybullet

    backend, task = small_backend
    calls = []
    real = pybullet.stepSimulation
    monkeypatch.setattr(pybullet, "stepSimulation", lambda **kw: (calls.append(1), real(**kw))[1])
    backend.reset(task)
    kp = backend.observe().truth["keypoints"]
    one_arm = short_fold(backend)
    two_arms = DualPickPlace(left=(one_arm.pick, one_arm.place), right=(tuple(kp["right_waist"]),
                             (kp["right_waist"][0] - 0.05, kp["right_waist"][1], 0.0)), lift=0.05)
    for action, substeps in ((two_arms, 2), (one_arm, 1),
                             (Fling(left=tuple(kp["left_shoulder"]), right=tuple(kp["right_shoulder"]),
                                    direction=(0.0, -1.0), place=(0.0, 0.15)), 1)):
        calls.clear()
        assert backend.substeps_for(action) == substeps
        m = backend.start(action)
        run(m)
        assert len(calls) == substeps * backend.last_motion_info["physics_steps"] > 0
    with pytest.raises(ValueError, match="pick_place_substeps"):
        SimBackend(pick_place_substeps=0)
    with pytest.raises(ValueError, match="dual_pick_place_substeps"):
        SimBackend(dual_pick_place_substeps=0)


def test_coarse_phases_of_a_fold_step_once_per_time_step(small_backend, monkeypatch) -> None:
    """``dual_pick_place_coarse_phases``: those phases of a two-arm pick&place take one
    physics step per world time step, the others ``dual_pick_place_substeps``; a phase name
    no plan has is refused, naming the setting."""
    backend, task = small_backend
    backend.reset(task)
    kp = backend.observe().truth["keypoints"]
    one_arm = short_fold(backend)
    two_arms = DualPickPlace(left=(one_arm.pick, one_arm.place), right=(tuple(kp["right_waist"]),
                             (kp["right_waist"][0] - 0.05, kp["right_waist"][1], 0.0)), lift=0.05)
    stepped = []
    real = backend.world.step
    monkeypatch.setattr(backend.world, "step", lambda n=1: (stepped.append(
        (backend._motion.plan.phase_at(backend._motion.t), n)), real(n))[1])
    monkeypatch.setattr(backend, "dual_pick_place_coarse_phases", frozenset({"lift", "carry"}))
    run(backend.start(two_arms))
    by_phase = {}
    for phase, n in stepped:
        by_phase.setdefault(phase, set()).add(n)
    assert by_phase["lift"] == by_phase["carry"] == {1}, by_phase
    assert by_phase["lower"] == {backend.dual_pick_place_substeps} == {2}, by_phase
    with pytest.raises(ValueError, match="dual_pick_place_coarse_phases.*carying"):
        SimBackend(dual_pick_place_coarse_phases=["lift", "carying"])


def _settle_only(sim: SimBackend) -> None:
    """A reference job without actions: the canonical garment at the target, settled."""
    sim.reference_configuration(Pose2D(0.05, 0.0, 0.0), lambda obs, i: None, key="settled")


def test_a_prefetched_reference_comes_from_the_second_process(monkeypatch) -> None:
    """measure_fold's reference is computed beside the run once the garment is reset; the
    run then uses it without simulating it itself, and a reset cancels what is pending."""
    from funnels.robots.sim import reference

    monkeypatch.setattr(reference, "_REFERENCES", {})
    b = SimBackend(image_size=64, generation=CHEAP)
    try:
        b.reset(make_task("shirt", "canonical", 0, 0, world=b.world))
        target = Pose2D(0.05, 0.0, 0.0)
        b.prefetch_reference(target, "settled", _settle_only)
        (pending,) = b.pending_references.values()
        assert pending.process.wait(timeout=120) == 0  # the child computed and stored it
        loads = []
        with monkeypatch.context() as m:
            m.setattr(b.world, "load", lambda *a, **k: loads.append(a))
            got = b.reference_configuration(target, lambda obs, i: None, key="settled")
        assert not loads and not b.pending_references  # used as it came, nothing set up here
        assert np.isfinite(got).all() and abs(got[:, 0].mean() - 0.05) < 0.02
        b.prefetch_reference(Pose2D(-0.05, 0.0, 0.0), "settled", _settle_only)
        (pending,) = b.pending_references.values()
        b.reset(b.task)  # a new episode: the old one's reference is not waited for
        assert not b.pending_references and pending.process.poll() is not None
        assert not os.path.exists(pending.folder)
    finally:
        b.close()


def _short_and_long(sim: SimBackend) -> None:
    """A reference job that makes two (here the same settled garment under two names)."""
    sim.reference_configuration(Pose2D(0.05, 0.0, 0.0), lambda obs, i: None, key="front")
    sim.reference_configuration(Pose2D(0.05, 0.0, 0.0), lambda obs, i: None, key="back")


def test_one_child_makes_several_references_and_hands_each_over_when_made(monkeypatch) -> None:
    """A job may make several references in one child: the first is used while the
    second is still coming; one the run has is not made again."""
    from funnels.robots.sim import reference

    monkeypatch.setenv("FUNNELS_CACHE_DIR", "")  # nothing from the disk: only the child
    monkeypatch.setattr(reference, "_REFERENCES", {})
    b = SimBackend(image_size=64, generation=CHEAP)
    target = Pose2D(0.05, 0.0, 0.0)
    try:
        b.reset(make_task("shirt", "canonical", 0, 0, world=b.world))
        b.prefetch_reference(target, ["front", "back"], _short_and_long)
        pending = b.pending_references[reference._cache_key(b, target, "front")]
        assert b.pending_references[reference._cache_key(b, target, "back")] is pending
        b.reference_configuration(target, lambda obs, i: None, key="front")
        assert pending.waiting == {reference._cache_key(b, target, "back")}  # the other still to come
        with monkeypatch.context() as m:  # handed over by the child, not computed here
            m.setattr(b.world, "load", lambda *a, **k: pytest.fail("computed in the run's process"))
            back = b.reference_configuration(target, lambda obs, i: None, key="back")
        assert pending.process.poll() is not None and not os.path.exists(pending.folder)
        assert np.isfinite(back).all() and abs(back[:, 0].mean() - 0.05) < 0.02

        del reference._REFERENCES[reference._cache_key(b, target, "back")]
        b.prefetch_reference(target, ["front", "back"], _short_and_long)
        assert list(b.pending_references) == [reference._cache_key(b, target, "back")]  # front is known
        again = b.reference_configuration(target, lambda obs, i: None, key="back")
        np.testing.assert_array_equal(again, back)  # the same, from a fresh process
    finally:
        b.close()


def test_the_canonical_garment_turned_over_twice_is_itself() -> None:
    from funnels.robots.sim.reference import flipped_over

    v = np.array([[0.1, 0.2, 0.004], [-0.05, 0.0, 0.012], [0.0, -0.1, 0.008]])
    f = flipped_over(v)
    np.testing.assert_allclose(f[:, 0], -v[:, 0])
    np.testing.assert_allclose(f[:, 2], [0.016 - 0.004, 0.016 - 0.012, 0.016 - 0.008])  # layers swap heights
    np.testing.assert_allclose(flipped_over(f), v)


def test_a_reference_from_a_fresh_process_is_kept_on_disk_for_the_same_code(monkeypatch, tmp_path) -> None:
    """The prefetch child stores what it computed; the next run of the same task loads it
    and starts no child; other code (or an unreadable file) computes it again."""
    from funnels.robots.sim import reference

    monkeypatch.setenv("FUNNELS_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(reference, "_REFERENCES", {})
    b = SimBackend(image_size=64, generation=CHEAP)
    target = Pose2D(0.05, 0.0, 0.0)
    try:
        b.reset(make_task("shirt", "canonical", 0, 0, world=b.world))
        b.prefetch_reference(target, "settled", _settle_only)
        (pending,) = b.pending_references.values()
        assert pending.process.wait(timeout=120) == 0
        first = b.reference_configuration(target, lambda obs, i: None, key="settled")
        (stored,) = (tmp_path / "references").glob("*.npy")
        np.testing.assert_array_equal(np.load(stored), first)

        reference._REFERENCES.clear()  # a new run: only the disk remembers
        b.prefetch_reference(target, "settled", _settle_only)
        assert not b.pending_references  # loaded, no child started
        np.testing.assert_array_equal(b.reference_configuration(target, lambda obs, i: None, key="settled"), first)

        reference._REFERENCES.clear()
        with monkeypatch.context() as m:
            m.setattr(reference, "code_version", lambda: "other code")
            b.prefetch_reference(target, "settled", _settle_only)
            assert len(b.pending_references) == 1  # not this code's: computed again
            b._cancel_prefetches()
        stored.write_bytes(b"not an array")
        assert not reference._load_stored(reference._cache_key(b, target, "settled"))
        monkeypatch.setenv("FUNNELS_CACHE_DIR", "")  # empty: no store at all
        assert reference.stored_path(reference._cache_key(b, target, "settled")) is None
    finally:
        b.close()


def test_monitor_flags_non_finite_and_off_table(backend: SimBackend, canonical_shirt) -> None:
    backend.reset(canonical_shirt)
    mon = ClothMonitor(backend)
    v = backend.world.vertices()
    mon.reset(v)
    bad = v.copy()
    bad[0, 0] = np.nan
    fault = mon.after_step(bad)
    assert "non-finite" in str(fault) and fault.blew_up  # forgivable after a release
    fallen = v - (0.0, 0.0, 0.2)
    mon.reset(fallen)  # already down there: no speed, only the position is wrong
    fault = mon.after_step(fallen)
    assert "left the table" in str(fault) and not fault.blew_up  # never forgiven
    mon.reset(v)
    assert mon.after_step(v) is None


def test_a_motion_may_start_from_cloth_hanging_near_the_limits(backend: SimBackend, canonical_shirt) -> None:
    """A cloth settled over the table's edge, its lowest vertex just above the limit, is
    not refused for sliding a few cm further; sliding past the allowance still is."""
    backend.reset(canonical_shirt)
    mon, lim = ClothMonitor(backend), backend.fault_limits
    v = backend.world.vertices()
    hanging = v - (0.0, 0.0, v[:, 2].min() - lim.min_z - 0.01)  # moved whole: no edge stretched
    mon.reset(hanging)
    assert mon.after_step(hanging - (0.0, 0.0, 0.05)) is None
    mon.reset(hanging)
    assert "left the table" in str(mon.after_step(hanging - (0.0, 0.0, lim.hang_growth + 0.02)))
    mon.reset(v)  # from cloth on the table the limit is the plain one
    assert "left the table" in str(mon.after_step(v - (0.0, 0.0, v[:, 2].min() - lim.min_z + 0.01)))
    edge = backend.world.config.table_half[0] + lim.off_table
    over = v + (edge - 0.01 - v[:, 0].max(), 0.0, 0.0)
    mon.reset(over)
    assert mon.after_step(over + (0.05, 0.0, 0.0)) is None


def test_a_motion_may_start_from_an_edge_stretched_near_the_limit(backend: SimBackend, canonical_shirt) -> None:
    """A vertex caught between layers keeps its edges stretched after a restore: a motion
    from there is not refused at its first step, but stretching it further still is."""
    backend.reset(canonical_shirt)
    mon = ClothMonitor(backend)
    v = backend.world.vertices()
    i, j = backend.edges[0]
    caught = v.copy()
    caught[i] = v[j] + (v[i] - v[j]) * 12.5  # its edges stretched over the 12x limit
    start = mon.stretch(caught)
    mon.reset(v)
    # The stretch a step before is in the words: a jump like this one is a blow-up, not a creep.
    assert f"stretched {start:.1f}x, limit 12.0; {mon.stretch(v):.1f}x 0.004 s before" in str(mon.after_step(caught))
    mon.reset(caught)  # restored there, or a motion begins there
    assert mon.after_step(caught) is None
    worse = v.copy()
    worse[i] = v[j] + (v[i] - v[j]) * 12.5 * 1.4
    assert f"limit {1.25 * start:.1f}" in str(mon.after_step(worse))  # one fast step is no speed fault


class _Log:
    def __init__(self) -> None:
        self.meshes: list[tuple] = []
        self.arm_states: list[dict] = []

    def mesh3d(self, entity, vertices, triangles, vertex_colors=None) -> None:
        self.meshes.append((entity, vertices.shape, triangles.shape, None if vertex_colors is None else vertex_colors.shape))

    def arms(self, joint_positions, base_poses=None) -> None:
        self.arm_states.append({k: v.copy() for k, v in joint_positions.items()})

    def image(self, entity, rgb) -> None:
        pass


def _ironing_stroke() -> dict:
    """The stroke of the ironing test, run in a fresh process (see below)."""
    from funnels.perception.masks import cloth_mask
    from funnels.skills.measure import observed_mask

    b = SimBackend(image_size=64, scene="ironing")
    log = _Log()
    b.attach_log(log)
    try:
        b.reset(make_task("shirt", "canonical", 0, 0, world=b.world, scene="ironing", vertex_budget=240))
        obs = b.observe()
        shape = obs.rgb.shape
        seen, true = observed_mask(obs), obs.truth["mask"]
        mask_iou = float((seen & true).sum() / (seen | true).sum())  # the board is not cloth
        blind = cloth_mask(obs.rgb, table_color=obs.truth["table_rgb"])  # board colour not left out
        blind_iou = float((blind & true).sum() / (blind | true).sum())
        top = b.world.board_top()
        before = b.world.vertices().copy()
        m = b.start(IronStroke(path=((0.0, -0.15, top), (0.0, 0.15, top))))
        status = run(m)
        still = bool(np.array_equal(before, b.world.vertices()))
        physics_steps = b.last_motion_info["physics_steps"]
        moved = np.abs(log.arm_states[len(log.arm_states) // 2]["right"] - log.arm_states[0]["right"]).max()
        out = dict(shape=shape, mask_iou=mask_iou, blind_iou=blind_iou, status=status.name, reason=m.reason, ticks=m.ticks, meshes=len(log.meshes),
                   last=log.meshes[-1][0], moved=float(moved), finite=bool(np.all(np.isfinite(b.world.vertices()))),
                   still=still, physics_steps=physics_steps)
        # Over cloth still moving (a rebuilt world not known to be at rest) the stroke steps
        # the physics; the cloth blows up (a vertex thrown 3 m up): the iron never touches
        # it, so the last good state comes back and the stroke goes on.
        b.restore_state(b.world.vertices())
        again = b.start(IronStroke(path=((0.0, -0.15, top), (0.0, 0.15, top))))
        bad = b.world.vertices()
        bad[5, 2] += 3.0
        b.world.set_vertices(bad)
        out.update(thrown=run(again).name, thrown_reason=again.reason, recovered=b.last_motion_info["recovered"],
                   thrown_top=float(b.world.vertices()[:, 2].max()))
        return out
    finally:
        b.close()


def test_ironing_stroke_and_per_tick_logging() -> None:
    # In a fresh process: pybullet keeps process-wide state that other tests' simulations
    # change, and after them this stroke blew up (deterministically) where a fresh process
    # runs it cleanly.
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        r = pool.apply(_ironing_stroke)
    assert r["shape"] == (64, 64, 3)
    assert r["mask_iou"] > 0.9 and r["blind_iou"] < r["mask_iou"] - 0.1, (r["mask_iou"], r["blind_iou"])
    assert r["status"] == "SUCCESS", r["reason"]
    assert r["meshes"] >= r["ticks"] and r["last"] == "world/cloth"
    assert r["moved"] > 0.05  # the iron arm's joints were logged as it moved
    assert r["finite"]
    # Over cloth at rest the stroke steps no physics: the cloth stays exactly where it lay.
    assert r["still"] and r["physics_steps"] == 0
    assert r["thrown"] == "SUCCESS", r["thrown_reason"]
    assert len(r["recovered"]) == 1 and "blew up" in r["recovered"][0] and r["thrown_top"] < 0.5
    no_iron = SimBackend(image_size=32)
    try:
        no_iron.reset(make_task("skirt", "canonical", 0, 0, world=no_iron.world, vertex_budget=240))
        assert "no iron" in no_iron.start(IronStroke(path=((0, 0, 0), (0.1, 0, 0)))).reason
    finally:
        no_iron.close()


def _fling_coverages() -> tuple[list[float], list[float]]:
    """Coverage before and after the expert's first fling on 10 crumpled shirts."""
    from funnels.perception.metrics import coverage
    from funnels.robots.base import Pose2D
    from funnels.skills.policies.expert import ExpertPolicy

    b = SimBackend(image_size=128, vertex_budget=240)
    expert = ExpertPolicy()
    before, after = [], []
    try:
        for seed in range(10):
            b.reset(make_task("shirt", "hard", 100 + seed, seed, world=b.world, vertex_budget=240, gen=CHEAP))
            obs = b.observe()
            before.append(coverage(obs.truth["mask"], obs.truth["goal_mask"]))
            refused: list = []  # as the skill does: a refused fling is re-planned or recentred first
            for _ in range(5):
                allowed = ("fling",) if not refused else ("fling", "pick_place")
                action = expert.act(obs, Pose2D(0.0, 0.0, 0.0), primitives=allowed, refused=refused)
                m = b.start(action)
                ok = run(m, max_ticks=200) is MotionStatus.SUCCESS
                if ok and isinstance(action, Fling):
                    break
                # A refusal or a detected fault (state restored) is retried, as the skill does.
                assert ok or "infeasible" in m.reason or "restored the last good state" in m.reason \
                    or "put back where the action found it" in m.reason, m.reason
                refused = [] if ok else refused + [action]
                obs = b.observe()
            else:
                raise AssertionError(f"no fling ran on seed {seed}: {m.reason}")
            obs = b.observe()
            after.append(coverage(obs.truth["mask"], obs.truth["goal_mask"]))
    finally:
        b.close()
    return before, after


def test_fling_raises_coverage_of_crumpled_shirts() -> None:
    """The expert's aligned fling on 10 unseen crumpled shirts (240-vertex meshes, to keep
    it to about a minute): coverage goes up on average, and on most of them. In a fresh
    process, as the ironing stroke: after other tests' simulations the same flings gave a
    mean gain of 0.03 (measured), where a fresh process gives the user's result."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        before, after = pool.apply(_fling_coverages)
    gains = np.array(after) - np.array(before)
    # Measured in a fresh process: mean gain 0.14-0.3, 7-10 of 10 up.
    assert gains.mean() > 0.1 and (gains > 0).sum() >= 6, (np.round(before, 2), np.round(after, 2))


def test_generation_skips_an_instance_that_blows_up(monkeypatch) -> None:
    """One mesh that cannot be settled must not end a 50-task generation: it is skipped,
    with a warning naming it, and a spare instance takes its place."""
    from funnels.robots.sim import tasks as tasks_module

    made: list[int] = []

    def fake_make_task(category, kind, inst, seed, **_):
        if not made and inst == tasks_module.seeds_for_split(category, "test", 1)[0]:
            made.append(inst)
            raise tasks_module.BlowUp("cloth fell through the table (z -2.38 m)")
        return inst

    monkeypatch.setattr(tasks_module, "make_task", fake_make_task)
    with pytest.warns(UserWarning, match="instance .* skipped: cloth fell through"):
        got = tasks_module.generate_tasks("shirt", "hard", "test", 3)
    assert len(got) == 3 and made[0] not in got
