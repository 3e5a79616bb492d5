"""Vertex rewards on constructed garments: a T-shaped grid of points stands in for a shirt."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from funnels.perception.reward import (
    DELTA_REWARD_SCALE,
    IMPLEMENTATION_ALPHA,
    Alignment,
    PlanarTransform,
    Rewards,
    best_alignment,
    canonical_scale,
    delta_rewards,
    halves_gap,
    mirror_correspondence,
    mirrored_goal,
    rewards,
)

SHOULDER_X = 0.24  # body half-width; sleeves reach out to |x| = 0.40
SLEEVE_Y = 0.15  # sleeves span y in [0.15, 0.30] of a body spanning [-0.30, 0.30]


# ----------------------------------------------------------------------------- garments
def tshirt(spacing: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A T-shaped grid centred on its bounding box, mirror-symmetric about x = 0.

    Returns:
        (N, 2) canonical vertices, the exact mirror index, and integer grid coordinates.
    """
    k, n = round(0.40 / spacing), round(0.60 / spacing)
    ix, iy = np.meshgrid(np.arange(-k, k + 1), np.arange(n + 1), indexing="ij")
    ix, iy = ix.ravel(), iy.ravel()
    x, y = ix * spacing, iy * spacing - 0.30
    keep = (np.abs(x) <= SHOULDER_X + 1e-9) | (y >= SLEEVE_Y - 1e-9)
    ix, iy = ix[keep], iy[keep]
    where = {(a, b): i for i, (a, b) in enumerate(zip(ix.tolist(), iy.tolist()))}
    mirror = np.array([where[(-a, b)] for a, b in zip(ix.tolist(), iy.tolist())])
    return np.stack([ix * spacing, iy * spacing - 0.30], axis=1), mirror, np.stack([ix, iy], 1)


def place(points: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Rotate by theta about the origin, then translate by (x, y)."""
    return PlanarTransform(pose[2], (pose[0], pose[1])).apply(points)


def fold_right_sleeve(canonical: np.ndarray) -> np.ndarray:
    """The right sleeve folded over the chest about the shoulder seam (|dx| up to 0.32)."""
    out = canonical.copy()
    sleeve = out[:, 0] > SHOULDER_X + 1e-9
    out[sleeve, 0] = 2 * SHOULDER_X - out[sleeve, 0]
    return out


def tuck_right_sleeve(canonical: np.ndarray) -> np.ndarray:
    """The right sleeve pushed in across the lower chest: every sleeve vertex moves 0.5 m."""
    out = canonical.copy()
    out[out[:, 0] > SHOULDER_X + 1e-9] += (-0.45, -0.22)
    return out


def fold_both_sleeves(canonical: np.ndarray) -> np.ndarray:
    out = canonical.copy()
    sleeve = np.abs(out[:, 0]) > SHOULDER_X + 1e-9
    out[sleeve, 0] = np.sign(out[sleeve, 0]) * (2 * SHOULDER_X - np.abs(out[sleeve, 0]))
    return out


CANON, MIRROR, GRID = tshirt()
SCALE = canonical_scale(CANON)
GOAL_POSE = (0.12, -0.05, 0.7)
GOAL = place(CANON, GOAL_POSE)


def crumpled(seed: int) -> np.ndarray:
    """A one-sided, noisy deformation of the goal: right sleeve folded, vertices jittered."""
    rng = np.random.default_rng(seed)
    shape = fold_right_sleeve(CANON) + rng.normal(0, 0.01, CANON.shape)
    return place(shape, GOAL_POSE)


def kabsch_svd(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Textbook SVD Kabsch of a onto b (rows are points), reflection-corrected."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, d]) @ u.T
    return r, cb - r @ ca


TERMS = ("r_unf", "r_c", "r_a", "r_ca", "inlier_fraction")


def assert_same(a: Rewards, b: Rewards, tol: float = 1e-9) -> None:
    for name in TERMS:
        assert getattr(b, name) == pytest.approx(getattr(a, name), abs=tol), name
    assert b.mirrored == a.mirrored


# ----------------------------------------------------------------------------- rigid / deform
@pytest.mark.parametrize("seed", range(5))
def test_pure_rigid_move_has_no_shape_error_and_alignment_equals_mean_displacement(seed: int) -> None:
    rng = np.random.default_rng(seed)
    move = PlanarTransform(rng.uniform(-math.pi, math.pi), tuple(rng.uniform(-0.3, 0.3, 2)))
    verts = move.apply(GOAL)
    r = rewards(verts, GOAL, canonical=CANON)
    displacement = np.linalg.norm(verts - GOAL, axis=1).mean() / SCALE
    assert r.r_c < 1e-9
    assert r.r_a == pytest.approx(displacement, abs=1e-9)
    assert r.r_unf == pytest.approx(displacement, abs=1e-9)
    assert r.r_ca == pytest.approx(0.6 * displacement, abs=1e-9)
    assert not r.mirrored
    assert r.inlier_fraction == 1.0
    assert math.remainder(r.transform.yaw - move.yaw, 2 * math.pi) == pytest.approx(0, abs=1e-9)
    np.testing.assert_allclose(r.transform.translation, move.translation, atol=1e-9)


@pytest.mark.parametrize(
    "deform",
    [lambda c: 0.85 * (c - c.mean(0)) + c.mean(0), fold_both_sleeves],
    ids=["shrunk", "both-sleeves-folded"],
)
def test_pure_deformation_at_goal_pose_has_no_alignment_error(deform) -> None:
    verts = place(deform(CANON), GOAL_POSE)
    r = rewards(verts, GOAL, canonical=CANON)
    assert r.r_a < 1e-9
    assert r.r_c > 0.02
    assert r.r_c == pytest.approx(r.r_unf, abs=1e-9)  # nothing left to explain by pose


def _pose_errors(shape: np.ndarray, iterations: int) -> tuple[float, float, Alignment]:
    """How far the fitted pose is from the true move, as mean vertex error and R_A error."""
    move = PlanarTransform(0.25, (0.08, -0.04))
    verts = move.apply(place(shape, GOAL_POSE))
    true_ra = np.linalg.norm(move.apply(GOAL) - GOAL, axis=1).mean() / SCALE
    fit = best_alignment(GOAL, verts, scale=SCALE, iterations=iterations)
    pose_error = np.linalg.norm(fit.aligned - move.apply(GOAL), axis=1).mean() / SCALE
    ra = rewards(verts, GOAL, canonical=CANON, iterations=iterations).r_a
    return pose_error, abs(ra - true_ra), fit


def test_tucked_sleeve_does_not_drag_the_alignment() -> None:
    shape = tuck_right_sleeve(CANON)
    plain_pose, plain_ra, _ = _pose_errors(shape, iterations=0)
    pose, ra, fit = _pose_errors(shape, iterations=5)
    assert plain_pose > 0.05 and plain_ra > 0.01  # the sleeve drags a plain fit ...
    assert pose < 1e-9 and ra < 1e-9  # ... and not the filtered one
    sleeve = CANON[:, 0] > SHOULDER_X + 1e-9
    np.testing.assert_array_equal(fit.inliers, ~sleeve)
    assert 1 <= fit.refits <= 5


def test_folded_sleeve_drags_the_filtered_alignment_less() -> None:
    # Folded about its seam, the sleeve's inner half moves less than tau and stays in.
    shape = fold_right_sleeve(CANON)
    plain_pose, plain_ra, _ = _pose_errors(shape, iterations=0)
    pose, ra, fit = _pose_errors(shape, iterations=5)
    assert pose < 0.5 * plain_pose and ra < 0.5 * plain_ra
    assert 0.8 < fit.inliers.mean() < 1.0


def test_refits_match_the_papers_composed_loop_and_stop_early() -> None:
    verts = crumpled(3)
    threshold = 0.3 * SCALE
    current = GOAL.copy()  # the paper: each refit moves the previous g'
    r, t = kabsch_svd(current, verts)
    current = current @ r.T + t
    for _ in range(5):
        keep = np.linalg.norm(current - verts, axis=1) <= threshold
        r, t = kabsch_svd(current[keep], verts[keep])
        current = current @ r.T + t
    fit = best_alignment(GOAL, verts, scale=SCALE, tau=0.3)
    np.testing.assert_allclose(fit.aligned, current, atol=1e-9)
    longer = best_alignment(GOAL, verts, scale=SCALE, tau=0.3, iterations=50)
    np.testing.assert_allclose(longer.aligned, fit.aligned, atol=1e-12)
    assert longer.refits == fit.refits < 5


@pytest.mark.parametrize("seed", range(3))
def test_closed_form_kabsch_equals_svd(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(50, 2))
    b = PlanarTransform(rng.uniform(-3, 3), (1.0, -2.0)).apply(a) + rng.normal(0, 0.3, a.shape)
    r, t = kabsch_svd(a, b)
    fit = best_alignment(a, b, scale=1.0, iterations=0)
    np.testing.assert_allclose(fit.transform.rotation, r, atol=1e-12)
    np.testing.assert_allclose(fit.transform.translation, t, atol=1e-12)
    np.testing.assert_allclose(fit.aligned, fit.transform.apply(a), atol=1e-12)


def test_too_few_inliers_keeps_the_unfiltered_fit() -> None:
    verts = crumpled(0)
    fit = best_alignment(GOAL, verts, scale=SCALE, tau=1e-6)
    plain = best_alignment(GOAL, verts, scale=SCALE, iterations=0)
    assert fit.refits == 0 and fit.inliers.all()
    assert fit.transform == plain.transform


# ----------------------------------------------------------------------------- mirror
def test_mirror_correspondence_finds_the_mirror_vertex() -> None:
    np.testing.assert_array_equal(mirror_correspondence(CANON), MIRROR)
    np.testing.assert_array_equal(mirror_correspondence(CANON + (1.5, -0.3)), MIRROR)
    # Two layers: front stays front, back stays back.
    layers = np.concatenate([np.c_[CANON, np.zeros(len(CANON))], np.c_[CANON, np.full(len(CANON), 0.005)]])
    np.testing.assert_array_equal(mirror_correspondence(layers, chunk=97), np.r_[MIRROR, MIRROR + len(CANON)])


def test_mirrored_goal_by_index_equals_reflection_about_the_goal_axis() -> None:
    by_index = mirrored_goal(GOAL, mirror_index=MIRROR)
    by_pose = mirrored_goal(GOAL, goal_pose=GOAL_POSE)
    np.testing.assert_allclose(by_index, by_pose, atol=1e-12)
    np.testing.assert_allclose(by_pose, place(CANON * (-1, 1), GOAL_POSE), atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_mirrored_garment_scores_like_the_unmirrored_one(seed: int) -> None:
    move = PlanarTransform(0.3 * seed - 0.2, (0.05 * seed, -0.03))
    plain = move.apply(crumpled(seed))
    flipped = plain[MIRROR]  # the same shape, garment turned over: i sits where m[i] sat
    base = rewards(plain, GOAL, canonical=CANON)
    assert not base.mirrored
    for how in ({"canonical": CANON}, {"size": (0.6, 0.8), "mirror_index": MIRROR},
                {"size": (0.6, 0.8), "goal_pose": GOAL_POSE}):
        r = rewards(flipped, GOAL, **how)
        assert r.mirrored
        for name in ("r_unf", "r_c", "r_a", "r_ca", "inlier_fraction"):
            assert getattr(r, name) == pytest.approx(getattr(base, name), abs=1e-9), name
        assert r.transform.yaw == pytest.approx(base.transform.yaw, abs=1e-9)
    unmirrored = rewards(flipped, GOAL, canonical=CANON, mirror=False)
    assert unmirrored.r_ca > base.r_ca + 0.05 and not unmirrored.mirrored


def test_select_unf_picks_by_the_unfactorised_distance() -> None:
    plain = crumpled(1)
    r = rewards(plain[MIRROR], GOAL, canonical=CANON, select="unf")
    assert r.mirrored
    assert r.r_unf == pytest.approx(rewards(plain, GOAL, canonical=CANON).r_unf, abs=1e-12)


def test_halves_gap_is_zero_only_when_one_half_lies_on_the_other() -> None:
    """The lengthwise fold's measure: the left half laid onto the right closes the gap; the
    same half laid beside the right one (as compact a shape) keeps it as wide as flat."""
    scale = canonical_scale(CANON)
    flat = halves_gap(place(CANON, GOAL_POSE), MIRROR, scale)  # anywhere on the table
    assert flat == pytest.approx(np.mean(2 * np.abs(CANON[:, 0])) / scale)
    folded = CANON.copy()
    folded[:, 0] = np.abs(folded[:, 0])
    assert halves_gap(place(folded, GOAL_POSE), MIRROR, scale) == pytest.approx(0.0, abs=1e-12)
    beside = folded.copy()
    left = CANON[:, 0] < 0
    beside[left, 0] += CANON[:, 0].max()  # drawn over to lie next to the right half
    assert halves_gap(beside, MIRROR, scale) > 0.8 * flat
    with pytest.raises(ValueError, match="scale"):
        halves_gap(CANON, MIRROR, 0.0)
    with pytest.raises(ValueError, match="mirror_index"):
        halves_gap(CANON, MIRROR[:-1], scale)


# ----------------------------------------------------------------------------- units
def test_normalisation_is_sqrt_of_the_canonical_bounding_box() -> None:
    assert SCALE == pytest.approx(math.sqrt(0.6 * 0.8))
    assert canonical_scale(place(np.c_[CANON, np.ones(len(CANON))], (3.0, 1.0, 0.0))) == pytest.approx(SCALE)
    verts = crumpled(2)
    a = rewards(verts, GOAL, canonical=CANON)
    b = rewards(verts, GOAL, size=(0.6, 0.8), mirror_index=MIRROR)
    assert_same(a, b)
    assert a.scale == pytest.approx(SCALE)
    assert a.r_unf == pytest.approx(np.linalg.norm(verts - GOAL, axis=1).mean() / SCALE)
    fit = best_alignment(GOAL, verts, scale=SCALE)
    assert a.r_c == pytest.approx(np.linalg.norm(verts - fit.aligned, axis=1).mean() / SCALE)
    assert a.r_a == pytest.approx(np.linalg.norm(fit.aligned - GOAL, axis=1).mean() / SCALE)
    assert a.r_ca == pytest.approx(0.4 * a.r_c + 0.6 * a.r_a)
    impl = rewards(verts, GOAL, canonical=CANON, alpha=IMPLEMENTATION_ALPHA)
    assert impl.r_ca == pytest.approx(0.65 * a.r_c + 0.35 * a.r_a)


@pytest.mark.parametrize("seed", range(3))
def test_a_garment_twice_the_size_gives_the_same_normalised_rewards(seed: int) -> None:
    move = PlanarTransform(0.4, (0.1, 0.2))
    verts = move.apply(crumpled(seed))
    small = rewards(verts, GOAL, canonical=CANON)
    big_pose = (2 * GOAL_POSE[0], 2 * GOAL_POSE[1], GOAL_POSE[2])
    big = rewards(2 * verts, place(2 * CANON, big_pose), canonical=2 * CANON)
    assert big.scale == pytest.approx(2 * small.scale)
    assert big.inlier_fraction == small.inlier_fraction < 1.0  # the tau filter did work
    for name in ("r_unf", "r_c", "r_a", "r_ca"):
        assert getattr(big, name) == pytest.approx(getattr(small, name), abs=1e-9), name
    assert big.transform.yaw == pytest.approx(small.transform.yaw, abs=1e-9)
    np.testing.assert_allclose(big.transform.translation, 2 * np.array(small.transform.translation), atol=1e-9)


def test_heights_are_ignored() -> None:
    verts = crumpled(4)
    lifted = np.c_[verts, np.random.default_rng(0).uniform(0, 0.3, len(verts))]
    assert rewards(lifted, np.c_[GOAL, np.zeros(len(GOAL))], canonical=CANON) == rewards(
        verts, GOAL, canonical=CANON
    )


@settings(derandomize=True, max_examples=25, deadline=None)
@given(
    yaw=st.floats(-math.pi, math.pi),
    tx=st.floats(-2, 2),
    ty=st.floats(-2, 2),
    seed=st.integers(0, 1000),
)
def test_moving_the_whole_scene_changes_nothing(yaw: float, tx: float, ty: float, seed: int) -> None:
    verts = crumpled(seed)
    world = PlanarTransform(yaw, (tx, ty))
    pose = world.apply([GOAL_POSE[:2]])[0]
    moved_pose = (pose[0], pose[1], GOAL_POSE[2] + yaw)
    a = rewards(verts, GOAL, size=(0.6, 0.8), goal_pose=GOAL_POSE)
    b = rewards(world.apply(verts), world.apply(GOAL), size=(0.6, 0.8), goal_pose=moved_pose)
    for name in ("r_unf", "r_c", "r_a", "r_ca", "inlier_fraction"):
        assert getattr(b, name) == pytest.approx(getattr(a, name), abs=1e-9), name
    assert b.mirrored == a.mirrored


# ----------------------------------------------------------------------------- deltas, errors
def _state(r_unf: float, r_c: float, r_a: float, alpha: float = 0.6) -> Rewards:
    return Rewards(r_unf, r_c, r_a, (1 - alpha) * r_c + alpha * r_a, alpha,
                   PlanarTransform.identity(), False, 1.0, 1.0)


def test_delta_rewards_are_improvements_over_the_scale() -> None:
    before, after = _state(0.30, 0.20, 0.10), _state(0.21, 0.20, 0.04)
    d = delta_rewards(before, after)
    assert d.unf == pytest.approx(0.09 / DELTA_REWARD_SCALE)
    assert d.c == pytest.approx(0.0)
    assert d.a == pytest.approx(0.06 / DELTA_REWARD_SCALE)
    assert d.ca == pytest.approx(0.6 * d.a + 0.4 * d.c)
    assert delta_rewards(after, before, scale=1.0).ca == pytest.approx(-(before.r_ca - after.r_ca))
    with pytest.raises(ValueError, match="alpha"):
        delta_rewards(before, _state(0.2, 0.2, 0.2, alpha=0.35))
    with pytest.raises(ValueError, match="scale"):
        delta_rewards(before, after, scale=0.0)


def test_delta_rewards_of_real_states() -> None:
    before = rewards(crumpled(0), GOAL, canonical=CANON)
    after = rewards(GOAL, GOAL, canonical=CANON)
    assert after.r_ca < 1e-12
    assert delta_rewards(before, after).ca == pytest.approx(before.r_ca / 0.072)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"goal": GOAL[:-1]}, "same vertices"),
        ({"goal": GOAL[:, :1]}, "shape"),
        ({"goal": np.where(np.arange(len(GOAL))[:, None] == 3, np.nan, GOAL)}, "NaN"),
        ({"canonical": None}, "exactly one"),
        ({"size": (0.6, 0.8)}, "exactly one"),
        ({"canonical": None, "size": (0.0, 0.8)}, "positive"),
        ({"canonical": None, "size": (0.6, 0.8)}, "mirror_index=, canonical= or goal_pose="),
        ({"mirror_index": MIRROR[:-1]}, "mirror_index"),
        ({"mirror_index": MIRROR + len(MIRROR)}, "outside"),
        ({"alpha": 1.5}, "alpha"),
        ({"tau": 0.0}, "tau"),
        ({"iterations": -1}, "iterations"),
        ({"select": "best"}, "select"),
    ],
)
def test_bad_arguments_say_what_is_wrong(kwargs: dict, match: str) -> None:
    args = {"goal": GOAL, "canonical": CANON} | kwargs
    goal = args.pop("goal")
    with pytest.raises(ValueError, match=match):
        rewards(crumpled(0), goal, **args)
