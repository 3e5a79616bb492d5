"""The UR5 backend on the simulated cell: simulated controllers carry the pybullet
grippers, the calibrated camera renders the sim, and a whole tree runs through it.

The cloth is the 240-vertex shirt: these tests are about the path through the drivers,
and it halves their physics time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import py_trees
import pytest

from test_sim_backend import run, slide_off_the_table
from test_ur5_support import write_config

from funnels.behaviours import runner
from funnels.behaviours.loader import load_tree
from funnels.behaviours.tick_log import NullLog
from funnels.robots.base import MotionStatus, PickPlace, Pose2D
from funnels.robots.sim.backend import SimBackend
from funnels.robots.ur5.config import load_config
from funnels.robots.ur5.sim_cell import SimulatedCellBackend, write_sim_calibration

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]


def cell_config(tmp: Path):
    """The example robot config with simulated arms, calibrated to the sim's camera."""
    cfg = load_config(write_config(tmp, driver="sim"))
    write_sim_calibration(cfg)
    return cfg


def drag_the_left_sleeve(cell: SimulatedCellBackend, sim: SimBackend, lift: float):
    """A fresh task, and a motion dragging its left sleeve 10 cm out and up (not polled yet)."""
    cell.reset()
    pick = cell.observe().truth["vertices"][sim.garment.keypoints["left_sleeve"]]
    return cell.start(PickPlace(pick=tuple(float(c) for c in pick),
                                place=(float(pick[0]) - 0.1, float(pick[1]) + 0.1, 0.0), lift=lift))


def test_pick_place_through_the_ur5_backend_moves_the_simulated_cloth(tmp_path: Path) -> None:
    sim = SimBackend(kind="canonical", seed=1, vertex_budget=240)
    cell = SimulatedCellBackend(cell_config(tmp_path), sim=sim)
    try:
        cell.reset()
        obs = cell.observe()
        assert obs.rgb.shape == (240, 240, 3) and obs.truth is not None
        i = sim.garment.keypoints["left_sleeve"]
        pick = obs.truth["vertices"][i]
        place = (float(pick[0]) - 0.1, float(pick[1]) + 0.1, 0.0)
        m = cell.start(PickPlace(pick=tuple(float(c) for c in pick), place=place, lift=0.1))
        while not m._released():
            assert m.poll() is MotionStatus.RUNNING, m.reason
        # A blow-up once the cloth is let go (as stacked fold layers do) is undone, and the
        # motion ends as it would have, like the sim backend's own motions.
        bad = sim.world.vertices()
        bad[5] += (0.0, 0.0, 3.0)
        sim.world.set_vertices(bad)
        sim.monitor.settled = False
        assert run(m) is MotionStatus.SUCCESS, m.reason
        assert len(m.recovered) == 1 and "blew up" in m.recovered[0]
        assert np.all(sim.world.vertices()[:, 2] < 0.5)
        moved = cell.observe().truth["vertices"][i]
        assert np.linalg.norm(moved[:2] - np.array(place[:2])) < 0.03
        assert cell.drivers["left"].commands or cell.drivers["right"].commands  # it went through the drivers
    finally:
        cell.close()
        sim.close()


def test_cloth_off_the_table_in_the_cell_puts_it_back_where_the_action_found_it(tmp_path: Path) -> None:
    """As on the sim backend: the states the monitor kept while the cloth slid hang past
    the edge already, so the action is undone whole."""
    sim = SimBackend(kind="canonical", seed=1, vertex_budget=240)
    cell = SimulatedCellBackend(cell_config(tmp_path), sim=sim)
    try:
        m = drag_the_left_sleeve(cell, sim, lift=0.1)
        assert m.status is MotionStatus.RUNNING, m.reason
        start = slide_off_the_table(sim)
        assert run(m) is MotionStatus.FAILURE
        assert "left the table" in m.reason and "put back where the action found it" in m.reason, m.reason
        np.testing.assert_allclose(sim.world.vertices(), start, atol=1e-5)
        np.testing.assert_allclose(sim.monitor.last_good, start, atol=1e-5)
        assert not sim.world.holding()
    finally:
        cell.close()
        sim.close()


def test_a_blow_up_in_the_cells_lift_lets_the_restored_cloth_fall_before_the_refusal(tmp_path: Path) -> None:
    """As on the sim backend: the last good state of a lift is mid-air; the refusal is
    reported with the cloth at rest on the table, not hanging where the grippers let go."""
    sim = SimBackend(kind="canonical", seed=1, vertex_budget=240)
    cell = SimulatedCellBackend(cell_config(tmp_path), sim=sim)
    try:
        m = drag_the_left_sleeve(cell, sim, lift=0.15)
        while sim.world.vertices()[:, 2].max() < 0.12:
            assert m.poll() is MotionStatus.RUNNING, m.reason
        good = sim.monitor.last_good.copy()
        bad = sim.world.vertices()
        bad[5] += (0.0, 0.0, 3.0)
        sim.world.set_vertices(bad)
        assert run(m) is MotionStatus.FAILURE and "restored the last good state" in m.reason, m.reason
        assert good[:, 2].max() > 0.1
        assert sim.monitor.settled and sim.world.vertices()[:, 2].max() < good[:, 2].max() - 0.03
        # The stopped arm's gripper is still closed (a stop holds what it holds), on nothing:
        # idle time must not grasp the cloth again where that arm stopped.
        assert cell.drivers["left"].state().gripper_closed
        grasps = cell.grasps
        cell.advance(0.5)
        assert cell.grasps == grasps and not sim.world.holding()
        # The next motion opens it before it moves, and grasps at its own pick.
        sleeve = sim.garment.keypoints["left_sleeve"]
        pick = sim.world.vertices()[sleeve]
        again = cell.start(PickPlace(pick=tuple(float(c) for c in pick),
                                     place=(float(pick[0]) - 0.1, float(pick[1]), 0.0), lift=0.05))
        assert run(again) is MotionStatus.SUCCESS, again.reason
        assert cell.grasps == grasps + 1
        assert sim.world.vertices()[sleeve, 0] < pick[0] - 0.05
    finally:
        cell.close()
        sim.close()
    with pytest.raises(ValueError, match="tick_time: expected simulated seconds per motion poll > 0, got 0"):
        SimulatedCellBackend(cell_config(tmp_path), tick_time=0)  # the wait above would divide by it


def test_fold_shirt_tree_runs_through_the_ur5_backend_on_simulated_arms(tmp_path: Path) -> None:
    """Every node of trees/fold_shirt.yaml runs through the UR5 backend (a canonical start,
    so the funnel converges at once and the test stays short). In a fresh process:
    pybullet's results depend on what ran before in one, and this fold, which holds
    alone, blew up after the other tests of its worker once their pick&places changed.
    On the default 480-vertex mesh: on a 240-vertex one this run's four-layer half fold
    blew up or dropped vertices through the table on 1 of 4 canonical shirts (seeds 1-4)
    before the folds laid their places on the cloth and on 2 of 4 after; at 480, on none
    of seeds 1-3 (session 31)."""
    import subprocess
    import sys

    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"import test_ur5_sim_cell as t; t.fold_shirt_through_the_cell(t.Path({str(tmp_path)!r}))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]


def fold_shirt_through_the_cell(tmp_path: Path) -> None:
    sim = SimBackend(kind="canonical", seed=1)
    cell = SimulatedCellBackend(cell_config(tmp_path), sim=sim)
    py_trees.blackboard.Blackboard.storage.pop("/fold", None)  # no result left by another test
    try:
        result = runner.run(load_tree(REPO / "trees" / "fold_shirt.yaml"), cell, NullLog())
    finally:
        cell.close()
        sim.close()
    # Funnel, keypoints and both folds ran through the UR5 drivers: grasp and release each.
    grips = [c for c in cell.drivers["left"].commands if c[0] == "gripper"]
    assert len(grips) >= 4, result.reason
    # The tree reached measure_fold: it measured, or its sim-only reference fold (run on the
    # sim's own arms, not through the cell) hit a pybullet blow-up, which it reports.
    fold = py_trees.blackboard.Blackboard.storage.get("/fold")
    assert (fold is not None and "r_unf" in fold) or result.reason.startswith(
        "measure_fold: the reference fold failed"), result.reason


def _settle_only(sim: SimBackend) -> None:
    sim.reference_configuration(Pose2D(0.0, 0.0, 0.0), lambda obs, i: None, key="settled")


def test_the_cell_makes_its_reference_folds_in_a_second_process(tmp_path: Path) -> None:
    """measure_fold's prefetch works through the cell as on the sim backend: the cell's
    reset calls the hook, and the reference comes from a fresh process, not from the
    cell's own world after the run (another history, and the run waits for it)."""
    sim = SimBackend(kind="canonical", seed=1, image_size=64)
    cell = SimulatedCellBackend(cell_config(tmp_path), sim=sim)
    try:
        resets = []
        cell.on_reset(lambda: resets.append(cell.sim.task))
        cell.reset()
        assert resets == [sim.task]
        cell.prefetch_reference(Pose2D(0.0, 0.0, 0.0), "settled", _settle_only)
        (pending,) = sim.pending_references.values()
        loads = []
        sim.world.load, load = (lambda *a, **k: loads.append(a)), sim.world.load
        try:
            got = cell.reference_configuration(Pose2D(0.0, 0.0, 0.0), lambda obs, i: None, key="settled")
        finally:
            sim.world.load = load
        assert not loads and pending.process.poll() is not None and np.isfinite(got).all()
    finally:
        cell.close()
        sim.close()


def test_ur5_sim_backend_is_registered_and_refuses_real_drivers(tmp_path: Path) -> None:
    from funnels.robots.base import make_backend

    cfg = load_config(write_config(tmp_path, driver="rtde"))
    write_sim_calibration(cfg)
    with pytest.raises(ValueError, match="driver.type: sim"):
        make_backend("ur5-sim", {"config": cfg, "sim": {"image_size": 64}})
    # A sim setting the cell does not honour is refused, not ignored.
    cfg = load_config(write_config(tmp_path, driver="sim", name="robot_sim.yaml"))
    write_sim_calibration(cfg)
    with pytest.raises(ValueError, match="'dual_pick_place_coarse_phases' is not supported on a simulated UR5 cell"):
        make_backend("ur5-sim", {"config": cfg, "sim": {"image_size": 64, "dual_pick_place_coarse_phases": ["lift"]}})


def test_funnels_run_on_ur5_sim_gives_the_cloth_the_trees_sim_settings_and_seed(tmp_path: Path, monkeypatch) -> None:
    """`funnels run TREE --backend ur5-sim`: the simulated cell's cloth is what the tree's
    `backend: {sim: ...}` asks (the pants tree's pants, the ironing board) from --seed's
    task, as on `--backend sim`; it used to be the default shirt, seed 0, whatever the tree."""
    from funnels.behaviours.cli import main

    seen: dict = {}
    close = SimulatedCellBackend.close

    def recording_close(self) -> None:
        seen.update(category=self.sim.category, scene=self.sim.scene, seed=self.sim.seed)
        close(self)

    monkeypatch.setattr(SimulatedCellBackend, "close", recording_close)
    config = write_config(tmp_path, driver="sim")
    write_sim_calibration(load_config(config))
    tree = tmp_path / "pants.yaml"
    tree.write_text("name: pants_reset\nbackend:\n  sim: {category: pants, kind: canonical, scene: ironing}\n"
                    "root:\n  reset_garment: {}\n")
    assert main(["run", str(tree), "--backend", "ur5-sim", "--config", str(config), "--seed", "3", "--no-log"]) == 0
    assert seen == {"category": "pants", "scene": "ironing", "seed": 3}
