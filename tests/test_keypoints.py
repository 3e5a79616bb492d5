"""detect_keypoints: template, learned and truth detectors, plausibility, checkpoints, the behaviour.

The simulator runs here (canonical shirts of test-split instances, which neither the
template nor the shipped checkpoint has seen); each settles once per process (~2 s).
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from funnels.behaviours import runner
from funnels.behaviours.loader import load_tree
from funnels.perception.keypoint_model import (
    KEYPOINT_NAMES,
    CheckpointError,
    GarmentTemplate,
    KeypointError,
    KeypointModel,
    check_keypoints,
)
from funnels.robots.base import NullBackend, Observation, PrivilegedStateMissing
from funnels.robots.sim.backend import SimBackend
from funnels.robots.sim.garments import make_garment, seeds_for_split
from funnels.robots.sim.tasks import make_task, place

TEST_SHIRTS = seeds_for_split("shirt", "test", 2)  # unseen instances: 4 and 5
POSES = [(0.05, -0.03, 0.4), (-0.06, 0.04, 2.6)]
# The shipped checkpoint's worst keypoint on these two shirts measured 2.6 cm (session 11's,
# trained with turned-over and recoloured renders; the one before it also 2.6); the template's 2.3 cm.
LEARNED_TOLERANCE_M = 0.04


@pytest.fixture(scope="module")
def sim():
    backend = SimBackend(category="shirt", kind="canonical", split="test")
    yield backend
    backend.close()


def observe(sim: SimBackend, instance: int, pose: tuple[float, float, float]) -> Observation:
    task = make_task("shirt", "canonical", instance, 0, world=sim.world)
    task.vertices = place(task.goal_canonical, pose)
    sim.reset(task)
    return sim.observe()


def errors(result: dict, obs: Observation) -> dict[str, float]:
    truth = obs.truth["keypoints"]
    return {n: float(np.linalg.norm(np.asarray(p) - truth[n])) for n, p in result["points"].items()}


def test_keypoint_names_match_the_simulator() -> None:
    for category, names in KEYPOINT_NAMES.items():
        assert tuple(make_garment(category, 0).keypoints) == names, category


@pytest.mark.parametrize("k", [0, 1])
def test_template_finds_every_shirt_keypoint_within_4cm(sim, k: int) -> None:
    from funnels.skills.keypoints import detect_keypoints

    obs = observe(sim, TEST_SHIRTS[k], POSES[k])
    result = detect_keypoints(obs, detector="template", category="shirt")
    assert set(result["points"]) == set(KEYPOINT_NAMES["shirt"])
    err = errors(result, obs)
    # 3.5 cm seen once: settling is order-dependent, and cloth friction 0.8 keeps more wrinkles.
    assert max(err.values()) < 0.04, err
    assert result["score"] > 0.9
    # Pixels are where the points project, and on the cloth.
    for n, uv in result["pixels"].items():
        c, r = int(round(uv[0])), int(round(uv[1]))
        assert obs.truth["mask"][r, c], n


def test_truth_detector_reads_the_simulator_and_fails_clearly_without(sim) -> None:
    from funnels.skills.keypoints import detect_keypoints

    obs = observe(sim, TEST_SHIRTS[0], POSES[0])
    result = detect_keypoints(obs, detector="truth")
    assert result["category"] == "shirt" and result["score"] == 1.0
    assert max(errors(result, obs).values()) < 1e-9
    real = Observation(obs.rgb, obs.depth, obs.camera, obs.time, truth=None)
    with pytest.raises(PrivilegedStateMissing, match="privileged state 'keypoints'"):
        detect_keypoints(real, detector="truth", category="shirt")
    with pytest.raises(PrivilegedStateMissing, match="'category'"):
        detect_keypoints(real, detector="template")
    # The template detector needs no truth at all.
    assert max(errors(detect_keypoints(real, detector="template", category="shirt"), obs).values()) < 0.04


def test_truth_detector_names_a_flipped_garments_sides_as_seen(sim) -> None:
    """A funnel may land a shirt back side up (the mirror counts as canonical): its true
    left keypoints then lie on the right, and the fold needs them named as seen."""
    from funnels.skills.keypoints import detect_keypoints

    obs = observe(sim, TEST_SHIRTS[0], POSES[0])
    kp = obs.truth["keypoints"]
    twin = {n: n.replace("left_", "@").replace("right_", "left_").replace("@", "right_") for n in kp}
    flipped = Observation(obs.rgb, obs.depth, obs.camera, obs.time,
                          truth={**obs.truth, "keypoints": {twin[n]: p for n, p in kp.items()}})
    result = detect_keypoints(flipped, detector="truth")
    for name, point in result["points"].items():
        np.testing.assert_allclose(point, kp[name], atol=1e-9)


_SHIPPED = Path(__file__).parent.parent / "skills" / "checkpoints" / "keypoints_shirt.pt"
needs_shipped_checkpoint = pytest.mark.skipif(
    not _SHIPPED.exists(), reason="skills/checkpoints/keypoints_shirt.pt is not shipped yet (issue 7: still training)"
)


@needs_shipped_checkpoint
def test_learned_checkpoint_loads_and_predicts_within_the_measured_tolerance(sim) -> None:
    from funnels.skills.keypoints import default_checkpoint, detect_keypoints

    model = KeypointModel.load(default_checkpoint("shirt"), category="shirt")
    assert model.names == KEYPOINT_NAMES["shirt"] and model.resolution == 128
    assert model.report["test"]["mean_px128"] < 3.0
    for k in (0, 1):
        obs = observe(sim, TEST_SHIRTS[k], POSES[k])
        result = detect_keypoints(obs, detector="learned", category="shirt", model=model)
        err = errors(result, obs)
        assert max(err.values()) < LEARNED_TOLERANCE_M, err


@needs_shipped_checkpoint
def test_the_learned_detector_finds_a_shirt_lying_back_up() -> None:
    """The funnel counts a shirt lying back side up as canonical (as many as half of its
    hard shirts end so): the shipped detector must find its keypoints, named as seen
    (the one trained on fronts only put them off the cloth on all 9 such funnelled
    shirts of session 11's funnel table)."""
    from funnels.perception.keypoint_model import mirror_name, names_for
    from funnels.robots.sim.camera import CameraConfig, make_camera, render
    from funnels.robots.sim.reference import flipped_over
    from funnels.skills.keypoints import default_checkpoint, detect_keypoints

    model = KeypointModel.load(default_checkpoint("shirt"), category="shirt")
    names = names_for("shirt")
    camera = make_camera(CameraConfig(), 480)
    for k, (x, y, theta) in enumerate(POSES):
        g = make_garment("shirt", TEST_SHIRTS[k])
        v = flipped_over(g.vertices)  # turned over about its axis: the back layer on top
        v[:, 2] += 0.005
        c, s = math.cos(theta), math.sin(theta)
        v[:, :2] = v[:, :2] @ np.array([[c, s], [-s, c]]) + (x, y)
        rgb, depth, _ = render(camera, v, g.triangles, g.face_layer)
        truth = {mirror_name(n): v[g.keypoints[n]] for n in names}  # sides named as seen
        found = detect_keypoints(Observation(rgb, depth, camera, 0.0), detector="learned", category="shirt",
                                 model=model)["points"]
        err = {n: float(np.linalg.norm((np.asarray(found[n]) - truth[n])[:2])) for n in names}
        assert max(err.values()) < LEARNED_TOLERANCE_M, err


@needs_shipped_checkpoint
def test_mismatched_or_corrupt_checkpoints_are_refused_naming_file_and_field(tmp_path: Path) -> None:
    from funnels.skills.keypoints import default_checkpoint

    shipped = default_checkpoint("shirt")
    with pytest.raises(CheckpointError, match=r"keypoints_shirt\.pt: field 'category' is 'shirt', but 'pants'"):
        KeypointModel.load(shipped, category="pants")
    ckpt = torch.load(shipped, map_location="cpu", weights_only=True)

    def write(name: str, **changes) -> Path:
        path = tmp_path / name
        torch.save(dict(ckpt, **changes), path)
        return path

    with pytest.raises(CheckpointError, match=r"wrong_names\.pt: field 'names'"):
        KeypointModel.load(write("wrong_names.pt", names=list(KEYPOINT_NAMES["shirt"])[::-1]))
    with pytest.raises(CheckpointError, match=r"pants\.pt: field 'names'"):
        KeypointModel.load(write("pants.pt", category="pants"))
    with pytest.raises(CheckpointError, match=r"res\.pt: field 'resolution'"):
        KeypointModel.load(write("res.pt", resolution=100))
    with pytest.raises(CheckpointError, match=r"head\.pt: field 'state_dict' does not fit"):
        KeypointModel.load(write("head.pt", head_channels=32))
    no_arch = {k: v for k, v in ckpt.items() if k != "arch"}
    torch.save(no_arch, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match=r"old\.pt: field 'arch' is missing"):
        KeypointModel.load(tmp_path / "old.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"junk\.pt: not a readable keypoint checkpoint"):
        KeypointModel.load(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match=r"missing\.pt: no such keypoint checkpoint"):
        KeypointModel.load(tmp_path / "missing.pt")


def test_implausible_keypoints_fail_with_the_reason() -> None:
    names, ref = GarmentTemplate("shirt").reference()
    theta = 0.7
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    xy = ref @ rot.T * 1.05 + [0.1, -0.05]
    assert check_keypoints(names, xy, ref)["residual"] < 1e-9  # any pose of the template itself is fine
    with pytest.raises(KeypointError, match="left and right keypoints are swapped"):
        check_keypoints(names, xy[[1, 0, 3, 2, 5, 4]], ref)
    with pytest.raises(KeypointError, match="left_sleeve and right_sleeve cross"):
        check_keypoints(names, xy[[1, 0, 2, 3, 4, 5]], ref)
    with pytest.raises(KeypointError, match="left_shoulder is .* cm from where the template puts it"):
        check_keypoints(names, xy[[2, 1, 0, 3, 4, 5]], ref)
    with pytest.raises(KeypointError, match="distances are 0.40 x the template's"):
        check_keypoints(names, xy * 0.4 / 1.05, ref)
    with pytest.raises(KeypointError, match="keypoints missing: right_waist"):
        check_keypoints(names, np.where(np.arange(6)[:, None] == 5, np.nan, xy), ref)
    mask = np.zeros((100, 100), bool)
    mask[40:60, 40:60] = True
    pixels = np.tile([[50.0, 50.0]], (6, 1))
    pixels[3] = (90, 50)
    with pytest.raises(KeypointError, match=r"right_shoulder is off the cloth \(31 px"):
        check_keypoints(names, xy, ref, pixels=pixels, mask=mask)


def test_the_behaviour_writes_the_blackboard_entry_in_a_tree(sim, tmp_path: Path) -> None:
    tree = tmp_path / "kp.yaml"
    tree.write_text(textwrap.dedent("""
        name: kp
        report: [keypoints]
        root:
          sequence:
            - detect_keypoints: {detector: template}
            - detect_keypoints: {detector: truth, keypoints: "{truth}"}
            - condition: "keypoints.score > 0.9 and truth.detector == 'truth' and len(keypoints.points) == 6"
    """))
    obs = observe(sim, TEST_SHIRTS[0], POSES[0])
    result = runner.run(load_tree(tree), sim, _NoLog())
    assert result.status == "SUCCESS", result.reason
    kp = result.report["keypoints"]
    assert kp["detector"] == "template" and kp["category"] == "shirt" and kp["image_size"] == [480, 480]
    assert max(errors(kp, obs).values()) < 0.04
    assert all(len(p) == 3 and all(isinstance(c, float) for c in p) for p in kp["points"].values())

    # On a backend without truth the truth detector FAILS with the reason (no crash).
    tree.write_text("name: kp\nroot: {detect_keypoints: {detector: truth, category: shirt}}\n")
    result = runner.run(load_tree(tree), NullBackend(), _NoLog())
    assert result.status == "FAILURE"
    assert "privileged state 'keypoints'" in result.reason


def test_a_selector_falls_back_on_the_template_where_the_learned_detector_refuses(sim, tmp_path: Path) -> None:
    """subtrees/funnel_keypoints.yaml's pattern: the learned detector first, the template
    where it refuses (here made to refuse: no view reaches a mean confidence of 1)."""
    tree = tmp_path / "kp.yaml"
    text = """
        name: kp
        report: [keypoints]
        root:
          selector:
            - detect_keypoints: {{detector: learned, min_confidence: {confidence}}}
            - detect_keypoints: {{detector: template}}
    """
    obs = observe(sim, TEST_SHIRTS[1], POSES[1])
    for confidence, used in ((1.0, "template"), (0.1, "learned")):
        tree.write_text(textwrap.dedent(text.format(confidence=confidence)))
        result = runner.run(load_tree(tree), sim, _NoLog())
        assert result.status == "SUCCESS", result.reason
        kp = result.report["keypoints"]
        assert kp["detector"] == used and max(errors(kp, obs).values()) < LEARNED_TOLERANCE_M


class _NoLog:
    """The tick log's interface, recording nothing."""

    path = None

    def __getattr__(self, name: str):
        return lambda *args, **kwargs: None


def test_a_training_render_turned_over_shows_the_back_with_its_sides_named_as_seen() -> None:
    """Augment(turn_over=1): the back layer on top, and the keypoints named as the truth
    detector names a shirt lying back up (a symmetric shirt's keypoints stay where they
    were); Augment(recolour=1) changes the cloth's colours, not the keypoints."""
    from funnels.perception.keypoint_model import Augment, KeypointDataset, names_for, render_sample
    from funnels.robots.sim.camera import BACK_RGB, FRONT_RGB, TABLE_RGB, CameraConfig, make_camera

    g = make_garment("shirt", 2)
    names = names_for("shirt")
    ds = KeypointDataset("shirt", names, vertices=[g.vertices.astype(np.float32)],
                         triangles=[g.triangles.astype(np.int32)], face_layer=[g.face_layer.astype(np.int8)],
                         keypoint_ids=[[int(g.keypoints[n]) for n in names]])
    camera = make_camera(CameraConfig(), 240)
    still = dict(rotation=0.0, translation=0.0, mirror=0.0, margin=(1.3, 1.3), jitter=0.0)

    def drawn(seed: int = 0, **augment):
        crop, _, _, uv = render_sample(ds, 0, np.random.default_rng(seed), camera=camera, resolution=64,
                                       augment=Augment(**still, **augment))
        cloth = crop[np.abs(crop.astype(int) - TABLE_RGB).sum(-1) > 60].astype(float)
        return cloth, uv

    def share(cloth, rgb):
        return float((np.abs(cloth - rgb).sum(-1) < 120).mean())

    front, uv_front = drawn()
    back, uv_back = drawn(turn_over=1.0)
    assert share(front, FRONT_RGB) > 0.8 and share(back, BACK_RGB) > 0.8
    assert np.abs(uv_back - uv_front).max() < 4.0  # pixels of the 240 px image
    colours = set()
    for seed in range(6):
        cloth, uv = drawn(seed, recolour=1.0)
        assert np.array_equal(uv, uv_front)
        colours.add(tuple(np.round(cloth.mean(0) / 40).astype(int)))
    assert len(colours) >= 3
