"""`funnels eval fold`: the folding table's bookkeeping, and fold_shirt.yaml end to end."""

from __future__ import annotations

import importlib.util
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from funnels.behaviours.cli import main
from funnels.skills.evaluate import FoldResult, read_fold_results, summarise_fold, tree_from_text, write_fold_results

REPO = Path(__file__).resolve().parents[1]


def rows() -> list[FoldResult]:
    return [
        FoldResult(0, "crumpled", r_unf=0.40, r_ca=0.30),
        FoldResult(1, "crumpled", r_unf=math.nan, r_ca=math.nan, error="RuntimeError: broke"),
        FoldResult(0, "funnel", success=True, r_unf=0.08, r_ca=0.05, iou=0.8, steps=3, wall=60.0),
        FoldResult(1, "funnel", r_unf=0.15, r_ca=0.09, iou=0.7, steps=10, fold_error="fold_half: refused", wall=70.0,
                   faults="Fling: the cloth blew up (an edge stretched 12.3x, limit 12.0); restored | Fling: out of reach"),
        FoldResult(2, "funnel", success=True, r_unf=0.09, r_ca=0.06, iou=0.8, steps=3, wall=600.0),
    ]


def test_success_rates_follow_the_threshold_and_broken_episodes_count_as_failures() -> None:
    s = summarise_fold(rows(), threshold=0.1)
    assert s["crumpled"]["success"] == 0.0 and s["crumpled"]["errors"] == 1
    assert s["crumpled"]["r_unf"] == pytest.approx(0.40)  # the broken one has no R_unf to average
    assert s["funnel"]["success"] == pytest.approx(2 / 3) and s["funnel"]["success_ca"] == pytest.approx(2 / 3)
    assert s["funnel"]["refused"] == pytest.approx(1 / 3)
    assert s["funnel"]["steps"] == pytest.approx(16 / 3)
    assert s["funnel"]["wall"] == 70.0  # the median: one 10-minute episode does not set it
    # A fold a skill refused or failed counts as a failure however close it measures
    # (fold_shirt.yaml stops there), at any threshold.
    assert summarise_fold(rows(), threshold=0.2)["funnel"]["success"] == pytest.approx(2 / 3)
    assert summarise_fold(rows(), threshold=0.2)["crumpled"]["success"] == 0.0
    assert "fling" not in s  # rows that were not run are not reported


def test_results_round_trip_through_the_csv(tmp_path: Path) -> None:
    path = write_fold_results(rows(), tmp_path)
    back = read_fold_results(path)
    assert [(r.index, r.start, r.success, r.steps, r.fold_error, r.faults, r.error) for r in back] == [
        (r.index, r.start, r.success, r.steps, r.fold_error, r.faults, r.error) for r in rows()]
    again, first = summarise_fold(back, 0.1), summarise_fold(rows(), 0.1)
    for start in first:
        assert again[start] == pytest.approx(first[start], nan_ok=True)


def test_a_rows_faults_list_refusals_and_the_faults_gone_on_from_in_order() -> None:
    from types import SimpleNamespace

    from funnels.robots.base import DoneMotion, MotionStatus
    from funnels.skills.evaluate import motion_faults

    went_on = SimpleNamespace(status=MotionStatus.SUCCESS, reason="",
                              recovered=["the cloth blew up (an edge stretched 12.5x, limit 12.0) at t=3.10 s (retreat)"])
    refused = DoneMotion(MotionStatus.FAILURE, "Fling: the left arm cannot reach [0.9, 0.1, 0.2]")
    assert motion_faults([DoneMotion(MotionStatus.SUCCESS), went_on, refused]) == [went_on.recovered[0], refused.reason]
    assert motion_faults([]) == []


def test_the_table_images_show_the_keypoints_each_fold_was_planned_from(tmp_path: Path) -> None:
    import json

    import cv2
    import numpy as np

    from funnels.skills.evaluate import save_fold_images

    before, after = np.full((64, 64, 3), 80, np.uint8), np.full((64, 64, 3), 90, np.uint8)
    keypoints = {"pixels": {"left_sleeve": [20.0, 30.0]}, "detector": "template"}
    save_fold_images(tmp_path, FoldResult(3, "funnel"), before, after, keypoints, np.full((64, 64), 1.2))
    assert json.loads((tmp_path / "003_funnel_keypoints.json").read_text()) == keypoints
    assert np.load(tmp_path / "003_funnel_before_depth.npy").shape == (64, 64)
    marked = cv2.imread(str(tmp_path / "003_funnel_keypoints.png"))
    assert (marked[30, 20] != 80).any() and (marked[5, 60] == 80).all()  # a dot at (col 20, row 30) only
    assert (cv2.imread(str(tmp_path / "003_funnel_before.png")) == 80).all()
    save_fold_images(tmp_path, FoldResult(4, "crumpled"), before, after, None)  # detection failed: no keypoints
    assert sorted(p.name for p in tmp_path.glob("004_*")) == ["004_crumpled_after.png", "004_crumpled_before.png"]


def test_a_fold_tables_views_keep_the_true_keypoints_for_keypoint_funnelled(tmp_path: Path) -> None:
    """A fold table run with any detector keeps the simulator's keypoints of each funnelled
    view beside the ones the folds used: bench/keypoint_funnelled.py scores detectors on it,
    each view with its fold's outcome; an older truth-detector run still reads."""

    from funnels.robots.base import Observation
    from funnels.robots.sim.camera import CameraConfig, make_camera
    from funnels.skills.evaluate import save_fold_images

    camera = make_camera(CameraConfig(), 64)
    before = Observation(np.full((64, 64, 3), 80, np.uint8), np.full((64, 64), 1.2, np.float32), camera, 0.0,
                         truth={"category": "shirt", "keypoints": {"left_sleeve": [0.1, 0.05, 0.01]}})
    learned = {"points": {"left_sleeve": [0.3, 0.0, 0.0]}, "pixels": {"left_sleeve": [5.0, 5.0]}, "detector": "learned"}
    images = tmp_path / "images"
    images.mkdir()
    save_fold_images(images, FoldResult(3, "funnel", iou=0.8), before.rgb, before.rgb, learned, before.depth, truth=before)
    save_fold_images(images, FoldResult(4, "funnel"), before.rgb, before.rgb, learned, before.depth)  # not funnelled
    write_fold_results([FoldResult(3, "funnel", success=True), FoldResult(4, "funnel")], tmp_path)

    spec = importlib.util.spec_from_file_location("keypoint_funnelled", REPO / "bench" / "keypoint_funnelled.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    # Task 4 has no truth: the learned keypoints saved with it are not it.
    [(task, seen, truth, ok, category)] = list(bench.views(tmp_path))
    assert (task, ok, category) == (3, True, "shirt") and np.array_equal(seen.depth, before.depth)
    assert {n: list(p) for n, p in truth.items()} == {"left_sleeve": [0.1, 0.05, 0.01]}
    (images / "003_funnel_truth_keypoints.json").unlink()  # a session 10 run: the folds used the truth
    save_fold_images(images, FoldResult(3, "funnel"), before.rgb, before.rgb, {**learned, "detector": "truth"}, before.depth)
    assert [t for t, *_ in bench.views(tmp_path)] == [3]


def test_the_fold_tables_summary_lists_the_rows_a_higher_stretch_limit_could_change(tmp_path: Path) -> None:
    faults = ("Fling: the cloth blew up (an edge stretched 12.1x, limit 12.0) at t=2.31 s (lift); restored the last "
              "good state | Fling is infeasible: left arm cannot reach [0.3, -0.1, 0.3]")
    rows = [FoldResult(0, "funnel", faults=faults), FoldResult(1, "funnel", success=True, faults="Fling: grasp missed"),
            FoldResult(2, "funnel", success=True, faults="the cloth blew up (an edge stretched 110.4x, limit 15.5; "
                                                          "3.2x 0.05 s before) at t=0.2 s")]
    back = read_fold_results(write_fold_results(rows, tmp_path))  # as --summarise reads them
    spec = importlib.util.spec_from_file_location("fold_table", REPO / "bench" / "fold_table.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    lines = bench.stretch_faults(back)
    assert len(lines) == 2 and "task   0" in lines[0] and "failed 12.1x/12" in lines[0]
    assert "task   2" in lines[1] and "ok" in lines[1] and "110.4x/15.5 (from 3.2x)" in lines[1]


def test_the_fold_tables_summary_counts_whose_keypoints_the_folds_used(tmp_path: Path) -> None:
    from funnels.skills.evaluate import fold_judge

    rows = [FoldResult(0, "funnel", success=True, r_unf=0.12, detector="learned"),
            FoldResult(1, "funnel", r_unf=0.18, detector="learned"),
            FoldResult(2, "funnel", success=True, r_unf=0.08, detector="template"),
            FoldResult(3, "funnel", fold_error="refused")]
    back = read_fold_results(write_fold_results(rows, tmp_path))
    spec = importlib.util.spec_from_file_location("fold_table", REPO / "bench" / "fold_table.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.detectors_used(back) == "learned 2 (1 ok), template 1 (1 ok)"
    # Re-judged as --summarise --threshold re-judges the table: at 0.2, both learned folds succeed.
    assert bench.detectors_used(back, fold_judge(0.2)) == "learned 2 (2 ok), template 1 (1 ok)"
    assert bench.detectors_used(back, fold_judge(0.1)) == "learned 2 (0 ok), template 1 (1 ok)"
    assert bench.detectors_used(read_fold_results(write_fold_results(rows[3:], tmp_path))) == ""


def test_threshold_pictures_pick_the_folds_either_side_by_the_measure_asked(tmp_path: Path) -> None:
    """`--pictures --measure halves_gap` (the pants measure) picks by the halves' gap, read
    back from the CSV; rows without it (older tables, broken episodes) are left out."""
    rows = [FoldResult(0, "funnel", r_unf=0.10, halves_gap=0.30), FoldResult(1, "funnel", r_unf=0.30, halves_gap=0.05),
            FoldResult(2, "funnel", r_unf=0.12, halves_gap=0.12), FoldResult(3, "funnel", r_unf=0.2),
            FoldResult(4, "funnel", error="RuntimeError: broke")]
    back = read_fold_results(write_fold_results(rows, tmp_path))
    spec = importlib.util.spec_from_file_location("fold_table", REPO / "bench" / "fold_table.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    inside, outside = bench.either_side(back, 0.1, "halves_gap", per_side=2)
    assert [r.index for r in inside] == [1] and [r.index for r in outside] == [2, 0]
    inside, outside = bench.either_side(back, 0.15)  # R_unf, as before
    assert [r.index for r in inside] == [0, 2] and [r.index for r in outside] == [3, 1]
    assert summarise_fold(back)["funnel"]["halves_gap"] == pytest.approx((0.30 + 0.05 + 0.12) / 3)
    # Re-judged as pants (--threshold 0.2 --halves-threshold ...): both must pass; no gap, no pass.
    assert summarise_fold(back, 0.2, 0.15)["funnel"]["success"] == pytest.approx(1 / 5)  # task 2 only
    assert summarise_fold(back, 0.2)["funnel"]["success"] == pytest.approx(3 / 5)  # R_unf alone: 0, 2, 3


def test_the_fold_speed_bench_builds_the_trees_the_fold_table_runs() -> None:
    """bench/fold_speed.py's funnel and fold trees load (a change to the evaluation trees'
    fields once broke it at its first job) and hold the nodes of the fold table's funnel row."""
    spec = importlib.util.spec_from_file_location("fold_speed", REPO / "bench" / "fold_speed.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    funnel = tree_from_text(bench.funnel_tree_text("tasks.npz", 3), "funnel")
    fold = tree_from_text(bench.fold_tree_text("shirt", 0.25), "fold")
    names = lambda tree: [type(n).__name__ for n in tree.root.iterate()]  # noqa: E731
    assert {"CanonicalizeAlign", "DetectKeypoints"} <= set(names(funnel))
    assert names(fold).count("FoldSleeves") == 1 and names(fold).count("FoldHalf") == 1
    speeds = [n.params.speed for n in fold.root.iterate() if type(n).__name__ in ("FoldSleeves", "FoldHalf")]
    assert speeds == [0.25, 0.25]


def test_a_summary_piped_into_a_reader_that_leaves_ends_without_a_traceback(tmp_path: Path) -> None:
    """`fold_table.py --summarise F | head` and `funnels list | head`: the reader closes the
    pipe (here before anything is written), and the command stops quietly."""
    path = write_fold_results(rows(), tmp_path)
    for command in ([sys.executable, str(REPO / "bench" / "fold_table.py"), "--summarise", str(path)],
                    [sys.executable, "-m", "funnels.behaviours.cli", "list"]):
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
        proc.stdout.close()
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=120) == 1 and "Traceback" not in err and "BrokenPipe" not in err, err


def test_reference_folds_are_found_by_task_file_content_not_path(tmp_path: Path) -> None:
    from funnels.skills.evaluate import reference_path

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    np.savez(tmp_path / "a" / "t.npz", vertices=np.zeros((4, 3)))
    np.savez_compressed(tmp_path / "b" / "t.npz", vertices=np.zeros((4, 3)))  # the same tasks, other bytes
    target = {"x": 0.0, "y": 0.0, "theta": 0.0}
    here, there = (reference_path("refs", str(tmp_path / f / "t.npz"), 3, "shirt", target, {}, 0.2) for f in "ab")
    assert here == there and here.name.startswith("003_shirt_")
    np.savez(tmp_path / "b" / "t.npz", vertices=np.ones((4, 3)))
    assert reference_path("refs", str(tmp_path / "b" / "t.npz"), 3, "shirt", target, {}, 0.2) != here
    assert reference_path("refs", str(tmp_path / "a" / "t.npz"), 3, "shirt", {**target, "x": 0.1}, {}, 0.2) != here
    assert reference_path("refs", str(tmp_path / "a" / "t.npz"), 3, "shirt", target, {}, 0.4) != here  # fold speed


def test_reference_folds_are_named_by_every_backend_setting() -> None:
    """A setting given at its default finds the same references as none given; another
    value, or a new default, does not (stored references were reused after a sim change)."""
    from funnels.robots.sim.backend import SimBackend
    from funnels.skills.evaluate import reference_settings

    backends = [SimBackend(), SimBackend(pick_place_substeps=1, seed=5), SimBackend(rest_before_pick_place=False)]
    try:
        plain, explicit, other = (reference_settings(b) for b in backends)
    finally:
        for b in backends:
            b.close()
    assert plain == explicit and plain != other
    assert plain["rest_before_pick_place"] is True


def test_a_fold_lying_flipped_over_is_measured_against_the_reference_turned_over(monkeypatch) -> None:
    """A shirt funnelled back side up folds with its layers stacked the other way round
    (docs/sim.md): measure_fold tells which way up it lies by the reference (its mirror
    fits better) and measures against the reference turned over, which the mirror alone
    does not match."""
    import numpy as np
    import py_trees

    from funnels.behaviours import runner
    from funnels.behaviours.tick_log import NullLog
    from funnels.perception.reward import halves_gap
    from funnels.robots.sim.backend import SimBackend
    from funnels.robots.sim.garments import FRONT, SEAM
    from funnels.robots.sim.tasks import make_task, place
    from funnels.skills import episode
    from funnels.skills.evaluate import MEASURE_TREE, tree_from_text

    sim = SimBackend(image_size=64)
    try:
        sim.reset(make_task("shirt", "canonical", 0, 0, world=sim.world))
        goal, g = sim.task.goal_canonical, sim.garment
        # A stand-in fold whose layers differ: the front layer lies 5 cm further up.
        reference = place(goal, (0.0, 0.0, 0.0))
        front = g.vertex_layer == FRONT
        reference[front, 1] += 0.05
        asked = []

        def fake_reference(backend, target, garment="shirt", lift=0.12, speed=0.2):
            asked.append(garment)
            return reference.copy()

        monkeypatch.setattr(episode, "reference_fold", fake_reference)
        scale = episode.canonical_scale(goal)

        def measured(vertices, **params):
            sim.world.set_vertices(vertices)
            text = MEASURE_TREE.format(target='{"x": 0, "y": 0, "theta": 0}', category="shirt")
            if params:
                text = text.replace('result: "{fold}"', 'result: "{fold}", flipped_reference: false')
            assert runner.run(tree_from_text(text, "measure"), sim, NullLog()).status == "SUCCESS"
            return py_trees.blackboard.Blackboard.storage["/fold"]

        fold = measured(reference)
        assert not fold["flipped"] and fold["r_unf"] < 1e-3 and asked == ["shirt"]
        # The halves' gap is reported beside R_unf (not judged): the fold's, as measured.
        assert fold["halves_gap"] == pytest.approx(halves_gap(reference, g.mirror_index, scale), rel=1e-3)
        turned = reference[g.turn_index]  # the same fold, garment turned over (back layer 5 cm up)
        fold = measured(turned)
        assert fold["flipped"] and fold["r_unf"] < 1e-3  # against the reference turned over
        fold = measured(turned, flipped_reference=False)
        # The mirror alone leaves the layers' offset: every front and back vertex 5 cm off.
        assert fold["flipped"] and fold["r_unf"] == pytest.approx(0.05 * np.mean(g.vertex_layer != SEAM) / scale,
                                                                  rel=0.05)
    finally:
        sim.close()


def test_a_pants_fold_is_judged_by_its_halves_gap_as_well(monkeypatch) -> None:
    """A pants fold must lay one leg on the other (halves' gap <= 0.18) as well as match the
    reference's shape (R_unf <= 0.2): R_unf alone scored rings (a leg drawn beside the
    other) as successes. A garment lying exactly as a stand-in reference that is the flat
    pants (R_unf 0, legs apart) fails as pants and passes as a shirt, whose fold has no
    mirror halves to judge."""
    import py_trees

    from funnels.behaviours import runner
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.sim.backend import SimBackend
    from funnels.robots.sim.tasks import make_task, place
    from funnels.skills import episode
    from funnels.skills.evaluate import MEASURE_TREE, tree_from_text

    assert episode.fold_thresholds("pants") == (0.20, 0.18) and episode.fold_thresholds("shirt") == (0.15, None)
    assert episode.fold_thresholds("pants", 0.3, 0.1) == (0.3, 0.1)
    sim = SimBackend(image_size=64, category="pants")
    try:
        sim.reset(make_task("pants", "canonical", 0, 0, world=sim.world))
        flat = place(sim.task.goal_canonical, (0.0, 0.0, 0.0))
        sim.world.set_vertices(flat)
        monkeypatch.setattr(episode, "reference_fold", lambda *a, **k: flat.copy())
        verdict = {}
        for garment in ("pants", "shirt"):
            text = MEASURE_TREE.format(target='{"x": 0, "y": 0, "theta": 0}', category=garment)
            assert runner.run(tree_from_text(text, "measure"), sim, NullLog()).status == "SUCCESS"
            verdict[garment] = dict(py_trees.blackboard.Blackboard.storage["/fold"])
    finally:
        sim.close()
    pants, shirt = verdict["pants"], verdict["shirt"]
    assert pants["r_unf"] < 1e-3 and pants["halves_gap"] > 0.3  # the legs lie apart
    assert not pants["success"] and pants["halves_threshold"] == 0.18 and pants["threshold"] == 0.2
    assert shirt["success"] and shirt["halves_threshold"] is None


def test_the_funnel_row_runs_what_fold_shirt_runs() -> None:
    """The table's funnel row is an inline copy of trees/subtrees/funnel_keypoints.yaml (with
    the evaluation's policy, steps and detector): with its defaults, the same nodes."""
    import inspect
    import json

    import yaml

    from funnels.skills import evaluate

    defaults = {k: v.default for k, v in inspect.signature(evaluate.run_fold_episode).parameters.items()}
    text = evaluate.FUNNEL_KEYPOINTS_TREE.format(
        target="{x: 0, y: 0, theta: 0}", tasks="t.npz", index=0, until=json.dumps({"iou": defaults["stop_iou"]}),
        steps=defaults["steps"], policy=json.dumps(defaults["policy"]),
        detect=evaluate.detect_step(defaults["detector"], 12), attempts=defaults["funnel_attempts"])
    row = yaml.safe_load(text)["root"]["sequence"][1]["retry"]
    sub = yaml.safe_load((REPO / "trees/subtrees/funnel_keypoints.yaml").read_text())
    args = {k: v.get("default") for k, v in sub["args"].items()}
    retry = sub["root"]["retry"]
    assert retry["attempts"] == "{attempts}" and row["attempts"] == args["attempts"]
    funnel_row, detect_row = row["child"]["sequence"]
    funnel_sub, detect_sub = retry["child"]["sequence"]["children"]
    assert list(funnel_row) == list(funnel_sub) == ["canonicalize_align"]
    f_row, f_sub = funnel_row["canonicalize_align"], funnel_sub["canonicalize_align"]
    assert f_row["until"] == args["until"] and f_row["max_steps"] == args["max_steps"]
    assert f_row["policy"] == f_sub["policy"]
    assert set(f_row) - {"name"} == set(f_sub) - {"name"}
    assert detect_row == detect_sub


def test_a_detector_chain_is_a_selector_trying_them_in_order_and_a_bad_one_is_one_line(tmp_path: Path,
                                                                                      capsys) -> None:
    import yaml

    from funnels.skills import evaluate

    step = yaml.safe_load(evaluate.detect_step("learned,template", 0))[0]
    detectors = [child["detect_keypoints"]["detector"] for child in step["selector"]["children"]]
    assert detectors == ["learned", "template"]
    assert list(yaml.safe_load(evaluate.detect_step("truth", 0))[0]) == ["detect_keypoints"]
    tasks = tmp_path / "t.npz"
    tasks.write_bytes(b"")
    for bad in ("learned,learned", "learned,templat"):
        with pytest.raises(SystemExit) as exited:  # argparse's own exit for a bad option value
            main(["eval", "fold", "--tasks", str(tasks), "--detector", bad])
        assert exited.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]  # after argparse's usage lines
        assert "--detector" in err and bad in err and "template, learned, truth" in err


def test_unknown_start_is_one_line_naming_the_choices(tmp_path: Path, capsys) -> None:
    tasks = tmp_path / "t.npz"
    tasks.write_bytes(b"")
    assert main(["eval", "fold", "--tasks", str(tasks), "--starts", "crumpled,flop"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--starts" in err and "crumpled, coverage, fling, funnel" in err and "flop" in err and len(err.splitlines()) == 1


def test_a_bad_policy_is_refused_before_any_work(tmp_path: Path, capsys) -> None:
    """A misspelt --policy used to run the task's reference fold (a minute) and then report a
    broken row; now it is argparse's one line, naming the known policies."""
    tasks = tmp_path / "t.npz"
    tasks.write_bytes(b"")
    for command in ("fold", "funnel"):
        for bad, said in (("experts", "coverage_fling, expert, value_maps"),
                          (f"value_maps:{tmp_path / 'none.pt'}", "none.pt not found"),
                          ("expert:x.pt", "takes no checkpoint")):
            with pytest.raises(SystemExit) as exited:
                main(["eval", command, "--tasks", str(tasks), "--policy", bad])
            assert exited.value.code == 2
            err = capsys.readouterr().err.strip().splitlines()[-1]
            assert "--policy" in err and said in err, err


def test_fold_table_bench_refuses_bad_rows_and_tasks_before_making_tasks(tmp_path: Path) -> None:
    """bench/fold_table.py checks --starts, --only and --policy as `funnels eval fold` does,
    before it generates the task file (minutes): one line each, no traceback."""
    made = tmp_path / "tasks"
    for args, said in ((["--starts", "funnel,flop"], "--starts: expected some of crumpled"),
                       (["--only", "5,a"], "--only: expected comma-separated task indices"),
                       (["--policy", "experts"], "--policy: expected one of")):
        run = subprocess.run([sys.executable, str(REPO / "bench" / "fold_table.py"), *args, "--tasks-dir", str(made),
                              "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
        assert run.returncode != 0 and said in run.stderr and "Traceback" not in run.stderr, run.stderr
    assert not made.exists()


def test_until_iou_reaches_the_episodes_and_a_bad_one_is_one_line(tmp_path: Path, capsys, monkeypatch) -> None:
    from funnels.robots.sim.tasks import make_task, save_tasks
    from funnels.skills import evaluate

    tasks = tmp_path / "t.npz"
    save_tasks([make_task("shirt", "canonical", 0, 0)], tasks)
    assert main(["eval", "fold", "--tasks", str(tasks), "--until-iou", "1.5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--until-iou" in err and "1.5" in err and len(err.splitlines()) == 1
    asked = []
    monkeypatch.setattr(evaluate, "evaluate_fold", lambda tasks, **kw: asked.append(kw) or [])
    main(["eval", "fold", "--tasks", str(tasks), "--until-iou", "0.6", "--out", str(tmp_path / "out")])
    main(["eval", "fold", "--tasks", str(tasks), "--out", str(tmp_path / "out")])
    assert asked[0]["stop_iou"] == 0.6
    assert "stop_iou" not in asked[1]  # the default: the key of runs stored before the option


def test_a_file_that_is_not_a_task_file_is_one_line_naming_it(tmp_path: Path, capsys) -> None:
    tasks = tmp_path / "notes.npz"
    tasks.write_text("not numpy")
    assert main(["eval", "fold", "--tasks", str(tasks)]) == 2
    err = capsys.readouterr().err.strip()
    assert "notes.npz: not a task file" in err and len(err.splitlines()) == 1


# The fixed easy task: `--seed 7` with `kind: easy, split: test`. Of easy seeds 1-8, it is
# the one whose fold succeeded on 13 Dec (the others: fold blow-ups in pybullet, a sleeve
# tucked under the template's, a missed grasp); see bench/fold_table.py for the rates.
EASY_SEED = 7


@pytest.mark.slow
def test_fold_shirt_folds_an_easy_shirt_end_to_end(tmp_path: Path) -> None:
    """`funnels run trees/fold_shirt.yaml` on a fixed easy task: the fold succeeds and the
    recording holds every tick. Run as a user runs it, in its own process (pybullet's
    results depend on what ran before in a process)."""
    config = tmp_path / "easy.yaml"
    config.write_text("kind: easy\nsplit: test\n")
    rrd = tmp_path / "fold.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "funnels.behaviours.cli", "run", str(REPO / "trees" / "fold_shirt.yaml"),
         "--config", str(config), "--seed", str(EASY_SEED), "--rrd", str(rrd), "--quiet"],
        capture_output=True, text=True, timeout=600,
    )
    summary = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr
    assert proc.returncode == 0, summary
    assert "fold_shirt: SUCCESS" in summary and "fold.success=True" in summary, summary
    ticks = int(re.search(r"(\d+) ticks", summary).group(1))

    from _ticklog_helpers import Recording

    rec = Recording(rrd)
    lanes = rec.entities("/tree/nodes/")
    root = next(lane for lane in lanes if lane.endswith("_fold_shirt"))
    assert rec.ticks(root, "StateChange:state") == list(range(ticks))
    [(measured_at, _)] = rec.series("/metrics/fold_r_unf", "Scalars:scalars")  # the measured fold is in the log
    frames = rec.ticks("/camera/rgb", "Image:buffer")
    assert frames[-1] == measured_at  # and its picture, the run's last
    # From the funnel's last step to the measure: its frame, the keypoints', and each fold's
    # (what it planned from), the first fold starting in the keypoints' tick.
    funnel_end = rec.ticks("/metrics/iou", "Scalars:scalars")[-1]
    assert len([t for t in frames if funnel_end <= t < measured_at]) >= 4, (frames, funnel_end, measured_at)


def test_a_fold_table_stopped_half_way_goes_on_where_it_stopped(tmp_path: Path, monkeypatch) -> None:
    """`funnels eval fold --out DIR --resume` (bench/fold_table.py always resumes): the rows
    are kept as each fold finishes; a resumed run runs only the missing ones and keeps the
    other starts' rows in the table; another run's folder is refused."""
    from funnels.robots.sim import reference
    from funnels.robots.sim.garments import make_garment
    from funnels.robots.sim.tasks import Task, save_tasks
    from funnels.skills import evaluate

    # Stand-in episodes on a task file with no physics behind it (simulating here would
    # change what later tests' pybullet does in this process).
    flat = [make_garment("shirt", i).vertices for i in range(3)]
    tasks = str(save_tasks([Task("shirt", i, "canonical", "train", v, (0.0, 0.0, 0.0), v) for i, v in enumerate(flat)],
                           tmp_path / "tasks.npz"))
    ran: list[tuple[int, str]] = []
    stop_at = [(2, "funnel")]

    def episode(path: str, index: int, start: str, **settings) -> FoldResult:
        if (index, start) in stop_at:
            raise KeyboardInterrupt
        ran.append((index, start))
        return FoldResult(index, start, success=start == "funnel", r_unf=0.1 + index / 100, r_ca=0.1)

    monkeypatch.setattr(evaluate, "run_fold_episode", episode)
    out = tmp_path / "table"
    fold = dict(workers=0, out=out, starts=("crumpled", "funnel"), steps=10)
    with pytest.raises(KeyboardInterrupt):
        evaluate.evaluate_fold(tasks, **fold)
    assert len(ran) == 5 and len(read_fold_results(out / "folds.csv")) == 5
    with pytest.raises(ValueError, match="holds another run .*episode"):
        evaluate.evaluate_fold(tasks, **{**fold, "steps": 5}, resume=True)
    stop_at.clear()
    ran.clear()
    results = evaluate.evaluate_fold(tasks, **fold, resume=True)
    assert ran == [(2, "funnel")] and len(results) == 6
    # One start of the finished run: nothing runs, and the table keeps both starts' rows.
    ran.clear()
    crumpled = evaluate.evaluate_fold(tasks, **{**fold, "starts": ("crumpled",)}, resume=True)
    assert ran == [] and [r.start for r in crumpled] == ["crumpled"] * 3
    assert len(read_fold_results(out / "folds.csv")) == 6
    # The code moves on: the finished rows are kept; a start not run yet is refused there.
    monkeypatch.setattr(reference, "code_version", lambda: "a later version")
    assert len(evaluate.evaluate_fold(tasks, **fold, resume=True)) == 6 and ran == []
    with pytest.raises(ValueError, match="unfinished run at another code version"):
        evaluate.evaluate_fold(tasks, **{**fold, "starts": ("fling",)}, resume=True)


def test_a_tasks_rows_wait_for_its_own_reference_and_not_for_every_tasks(tmp_path: Path) -> None:
    """The fold table's reference folds (one process each, before the task's rows) no
    longer all run before the first row: on Ray each free worker takes the earliest job
    that can start, a row once its own task's reference is stored. Stand-in jobs: a
    prerequisite writes a file its rows read (a row run before it would fail)."""
    from funnels.skills import evaluate

    files = {i: tmp_path / f"{i}.txt" for i in range(4)}
    first = {i: (f, f"reference {i}") for i, f in files.items()}
    jobs = [(files[i],) for i in (0, 1, 2, 3, 0, 2)]
    for workers in (0, 1):  # here, then on a local Ray with one worker
        for f in files.values():
            f.unlink(missing_ok=True)
        try:
            got = list(evaluate.map_jobs_after(Path.write_text, first, {}, Path.read_text, jobs, {},
                                               needs=lambda job: int(job[0].stem), workers=workers,
                                               ray_address=None))
        finally:
            if workers:
                import ray

                ray.shutdown()
        assert sorted(v for k, v in got if k == "job") == sorted(f"reference {i}" for i in (0, 1, 2, 3, 0, 2))
        assert sorted(v for k, v in got if k == "first") == [11] * 4  # characters written: once per task
        kinds = [k for k, _ in got]
        if workers == 0:  # in one process: every reference, then the rows in order (its history as before)
            assert kinds == ["first"] * 4 + ["job"] * 6
        if workers == 1:  # one at a time: each task's first row right after its reference
            assert kinds == ["first", "job"] * 4 + ["job"] * 2


def test_eval_config_reaches_every_episode_and_a_bad_one_names_its_line(tmp_path: Path, capsys,
                                                                        monkeypatch) -> None:
    """`funnels eval fold|funnel --config FILE`: the sim settings every episode (and the
    run's key) gets; a setting the sim does not have is bad input at its line, before
    anything runs."""
    import json

    from funnels.robots.sim.tasks import make_task, save_tasks
    from funnels.skills import evaluate

    tasks = tmp_path / "t.npz"
    save_tasks([make_task("shirt", "canonical", 0, 0)], tasks)
    good, bad = tmp_path / "fine.yaml", tmp_path / "typo.yaml"
    good.write_text("pick_place_substeps: 1\nplans: {carry_speed: 0.3}\n")
    bad.write_text("pick_place_substeps: 1\npick_place_substep: 2\n")
    asked = []
    monkeypatch.setattr(evaluate, "evaluate_fold", lambda tasks, **kw: asked.append(kw) or [])
    monkeypatch.setattr(evaluate, "evaluate_funnel", lambda tasks, **kw: asked.append(kw) or [])
    for command in ("fold", "funnel"):
        assert main(["eval", command, "--tasks", str(tasks), "--config", str(bad), "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert "typo.yaml:2" in err and "pick_place_substep" in err and "did you mean 'pick_place_substeps'" in err
        main(["eval", command, "--tasks", str(tasks), "--config", str(good), "--out", str(tmp_path / command)])
    assert len(asked) == 2  # the bad files ran nothing
    fold, funnel = asked
    assert fold["backend"] == {"pick_place_substeps": 1, "plans": {"carry_speed": 0.3}}
    assert funnel["backend"] == {"category": "shirt", "pick_place_substeps": 1, "plans": {"carry_speed": 0.3}}
    # The settings are part of the run's key: a run with other settings does not resume it.
    assert evaluate.run_key(str(tasks), fold) != evaluate.run_key(str(tasks), {**fold, "backend": {}})
    assert json.dumps(evaluate.run_key(str(tasks), fold))  # stored as JSON in OUT/run.json


def test_a_ray_cluster_that_refuses_this_process_is_one_line_naming_the_address(monkeypatch, capsys) -> None:
    """Ray >= 2.59 starts clusters with token authentication on; a driver in another mode
    gets only retry logs and a ConnectionError. `--ray-address` says what to set instead,
    through `funnels eval fold` and `funnels train funnel` alike (a ValueError: exit 2)."""
    import ray

    from funnels.skills import evaluate

    def refuse(*args, **kwargs):
        raise ConnectionError("Failed to connect to Ray cluster at 10.0.0.9:6379")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", refuse)
    with pytest.raises(evaluate.RayJoinError, match=r"--ray-address 10.0.0.9:6379: could not join .*RAY_AUTH_MODE"):
        evaluate.init_ray(2, "10.0.0.9:6379")
    assert issubclass(evaluate.RayJoinError, ValueError)  # the CLIs' one-line bad-input path
    from funnels.skills.policies import training

    monkeypatch.setattr(training, "train", lambda *a, **k: evaluate.init_ray(1, k["ray_address"]))
    assert training.main(["--out", "unused", "--ray-address", "10.0.0.9:6379"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("funnels train funnel: --ray-address 10.0.0.9:6379") and len(err.splitlines()) == 1
