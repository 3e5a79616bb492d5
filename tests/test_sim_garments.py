"""Procedural garments: every category meshes, under budget, symmetric, labelled."""

from __future__ import annotations

import numpy as np
import pytest

from funnels.robots.sim.garments import (
    BACK,
    CATEGORIES,
    FRONT,
    SEAM,
    make_garment,
    seeds_for_split,
    split_of,
)

KEYPOINTS = {
    "shirt": {"left_sleeve", "right_sleeve", "left_shoulder", "right_shoulder", "left_waist", "right_waist"},
    "pants": {"left_waist", "right_waist", "left_leg", "right_leg", "crotch"},
    "skirt": {"left_waist", "right_waist", "left_hem", "right_hem"},
    "dress": {"left_shoulder", "right_shoulder", "left_waist", "right_waist", "left_hem", "right_hem"},
    "jumpsuit": {"left_sleeve", "right_sleeve", "left_shoulder", "right_shoulder", "left_leg", "right_leg", "crotch"},
}


@pytest.mark.parametrize("category", CATEGORIES)
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_garment_mesh_is_valid(category: str, seed: int) -> None:
    g = make_garment(category, seed)
    n = g.n_vertices
    assert 380 <= n <= 480
    assert max(g.size) < 0.7
    assert g.triangles.min() >= 0 and g.triangles.max() < n
    assert len(np.unique(g.triangles)) == n  # no orphan vertices
    v = g.vertices
    # Every triangle has area (no slivers left by snapping to the outline).
    e1, e2 = v[g.triangles[:, 1]] - v[g.triangles[:, 0]], v[g.triangles[:, 2]] - v[g.triangles[:, 0]]
    assert (np.linalg.norm(np.cross(e1, e2), axis=1) / 2).min() > 1e-5
    # Layers: front above back, seams in between; both layers have faces.
    assert set(np.unique(g.vertex_layer)) == {FRONT, BACK, SEAM}
    assert v[g.vertex_layer == FRONT, 2].min() > v[g.vertex_layer == BACK, 2].max()
    assert set(np.unique(g.face_layer)) == {FRONT, BACK}
    # Mirror symmetry is exact and an involution.
    m = g.mirror_index
    assert np.array_equal(m[m], np.arange(n))
    np.testing.assert_allclose(v[m] * [-1, 1, 1], v, atol=1e-12)
    assert set(g.keypoints) == KEYPOINTS[category]
    for name, i in g.keypoints.items():
        if name.startswith("left_"):
            assert v[i, 0] < 0 and m[i] == g.keypoints["right_" + name[5:]]


def test_instances_differ_and_repeat() -> None:
    a, b, a2 = make_garment("shirt", 3), make_garment("shirt", 4), make_garment("shirt", 3)
    assert a.params != b.params
    np.testing.assert_array_equal(a.vertices, a2.vertices)


def test_split_is_fixed_and_disjoint() -> None:
    train = seeds_for_split("pants", "train", 40)
    test = seeds_for_split("pants", "test", 10)
    assert not set(train) & set(test)
    assert all(split_of("pants", s) == "test" for s in test)
    frac = np.mean([split_of("dress", s) == "test" for s in range(2000)])
    assert 0.15 < frac < 0.25


def test_vertex_budget_is_respected() -> None:
    g = make_garment("jumpsuit", 2, vertex_budget=240)
    assert 180 <= g.n_vertices <= 240


@pytest.mark.parametrize("category", CATEGORIES)
def test_meshes_have_no_bowties_or_unused_vertices(category: str) -> None:
    """pybullet's loadSoftBody hangs on faces touching at a point only, or unused vertices."""
    from funnels.robots.sim.garments import vertex_fans

    for seed in range(8):
        g = make_garment(category, seed)
        assert len(np.unique(g.triangles)) == g.n_vertices
        assert all(len(f) == 1 for f in vertex_fans(g.triangles, g.n_vertices)), (category, seed)


def test_many_instances_mesh_with_an_exact_mirror() -> None:
    """Instances whose sliver/bowtie clean-up once broke the symmetry (a KeyError in the
    mirror lookup) now mesh, and their mirror is an involution."""
    from funnels.robots.sim.garments import make_garment

    for category, seed in [("shirt", 38), ("shirt", 3000), ("shirt", 3045), ("jumpsuit", 88)]:
        g = make_garment(category, seed)
        assert (g.mirror_index[g.mirror_index] == np.arange(g.n_vertices)).all()


@pytest.mark.parametrize("category", CATEGORIES)
def test_turning_a_garment_over_relabels_its_own_mesh(category: str) -> None:
    """``turn_index`` is exact: the garment turned over (mirrored, layers swapped) is the
    same mesh with its vertices relabelled, so its fold is the front-up fold relabelled
    (what measure_fold relies on for a shirt funnelled back side up)."""
    from funnels.robots.sim.reference import flipped_over

    for seed in (0, 38):
        g = make_garment(category, seed)
        t = g.turn_index
        assert (t[t] == np.arange(g.n_vertices)).all()  # turning over twice is the identity
        np.testing.assert_array_equal(flipped_over(g.vertices), g.vertices[t])
        assert {tuple(sorted(f)) for f in g.triangles} == {tuple(sorted(f)) for f in t[g.triangles]}
        layer = g.vertex_layer
        assert ((layer == SEAM) == (layer[t] == SEAM)).all() and ((layer == FRONT) == (layer[t] == BACK)).all()


def test_tasks_generate_writes_a_task_file_and_refuses_a_bad_category(tmp_path, capsys) -> None:
    """`funnels tasks generate`: the file holds the asked-for tasks; a misspelt category is
    one line naming the categories, before anything is generated."""
    from funnels.behaviours.cli import main
    from funnels.robots.sim.tasks import load_tasks

    out = tmp_path / "pants.npz"
    assert main(["tasks", "generate", "--category", "pants", "--kind", "easy", "--n", "1", "--seed", "3",
                 "--out", str(out)]) == 0
    [task] = load_tasks(out)
    assert (task.category, task.kind) == ("pants", "easy")
    capsys.readouterr()
    assert main(["tasks", "generate", "--category", "pant", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["funnels: --category 'pant': expected one of " + ", ".join(CATEGORIES)]
    assert not (tmp_path / "x.npz").exists()
