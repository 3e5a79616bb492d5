"""Procedural two-layer garment meshes for the five Cloth Funnels categories.

Every instance is a flat, left-right symmetric outline (a polygon in the garment's own
frame: x to the garment's *left-right* axis, y from hem to neck, metres) sampled from a
per-category parametric family with a seed, meshed on a regular triangle grid clipped to
the outline (boundary vertices snapped onto it), then doubled into a front and a back
layer. The layers share the vertices of the closed seams (sides, shoulders, sleeve seams)
and are open where a real garment is open (neck, waist, cuffs, hems, leg openings), so
the cloth can be turned inside out, tent and fold the way a real one does.

Conventions:
    * ``left`` in a keypoint name means the ``-x`` side of the canonical garment as seen
      from above with the front layer up (the viewer's left, the wearer's right).
    * The canonical configuration lies flat, centred at the origin: back layer at z=0,
      seam vertices at ``gap/2``, front layer at ``gap`` (2 cm apart, as measured:
      closer layers pass through each other at load).
    * ``mirror_index[i]`` is the vertex that ``i`` becomes under x -> -x (exact: the grid,
      the snapping and the layer split are all mirror symmetric by construction).
    * ``turn_index[i]`` is the vertex that ``i`` becomes when the garment is turned over
      about its body axis (x -> -x and the layers swapped: a front vertex takes the place
      of its mirror's back twin). Exact too, since both layers are one outline's grid; so
      the garment turned over is the same mesh relabelled, and so is anything done to it.

Vertex budget: 480 vertices per garment by default. SIM_NOTES measured pybullet's
mass-spring cloth with self-collision at 1/240 s: ~500 vertices cost ~10 ms per step at
rest and are stable; ~1000 exploded in every variant tried, and cost grows faster than
the vertex count (table contact dominates). The grid spacing is chosen per instance
(bisection) so every garment lands just under the budget whatever its area.

Train/test split: an instance is in the test split when a hash of (category, seed) falls
in the lowest 20 % (:func:`split_of`), so the split is fixed, independent of how many
instances are drawn, and the test meshes are never seen in training.
"""

from __future__ import annotations

import copy
import hashlib
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

CATEGORIES: tuple[str, ...] = ("shirt", "pants", "skirt", "dress", "jumpsuit")
TEST_FRACTION = 0.2
MAX_EXTENT = 0.68  # metres; the paper's garments are under 0.7 m
LAYER_GAP = 0.02  # metres between front and back at load (SIM_NOTES: 2 cm works)

FRONT, BACK, SEAM = 0, 1, 2


@dataclass
class Outline:
    """The right half (x >= 0) of a symmetric garment outline.

    ``points`` run from a point on the axis (x = 0) round the right side to another point
    on the axis; ``open_edges[k]`` says whether the edge points[k] -> points[k+1] is an
    opening (the layers are not joined there). ``keypoints`` are right-side (or axis)
    positions by name without the side prefix, e.g. ``"sleeve"`` -> left/right_sleeve.
    """

    points: list[tuple[float, float]]
    open_edges: list[bool]
    keypoints: dict[str, tuple[float, float]]
    params: dict[str, float]

    def polygon(self) -> tuple[np.ndarray, np.ndarray]:
        """The full closed polygon (K, 2) and per-edge open flags (K,)."""
        right = np.asarray(self.points, dtype=np.float64)
        left = right[-2:0:-1] * np.array([-1.0, 1.0])  # mirrored, axis points not repeated
        poly = np.concatenate([right, left])
        flags_right = list(self.open_edges)
        # Left edges in reverse order: edge k on the left mirrors right edge (n-2-k) ...
        flags_left = list(reversed(self.open_edges))
        flags = np.array(flags_right + flags_left, dtype=bool)
        assert len(flags) == len(poly)
        return poly, flags


# ------------------------------------------------------------------- category families
def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _shirt(rng: np.random.Generator) -> Outline:
    """Long-sleeve shirt: T shape with sleeves angled down (keeps it under 0.7 m)."""
    p = dict(
        length=_u(rng, 0.50, 0.62),
        torso_width=_u(rng, 0.30, 0.38),
        waist_ratio=_u(rng, 0.92, 1.05),
        neck_width=_u(rng, 0.10, 0.14),
        neck_depth=_u(rng, 0.02, 0.05),
        shoulder_drop=_u(rng, 0.02, 0.04),
        sleeve_angle=math.radians(_u(rng, 25.0, 45.0)),
        sleeve_length=_u(rng, 0.20, 0.28),
        cuff_width=_u(rng, 0.07, 0.10),
        armhole=_u(rng, 0.12, 0.16),
    )
    top, bottom = p["length"] / 2, -p["length"] / 2
    a0 = (0.0, top - p["neck_depth"])
    a1 = (p["neck_width"] / 2, top)
    a2 = (p["torso_width"] / 2, top - p["shoulder_drop"])
    c, s = math.cos(p["sleeve_angle"]), math.sin(p["sleeve_angle"])
    a3 = (a2[0] + p["sleeve_length"] * c, a2[1] - p["sleeve_length"] * s)
    a4 = (a3[0] - p["cuff_width"] * s, a3[1] - p["cuff_width"] * c)
    a5 = (p["torso_width"] / 2, top - p["armhole"] - p["shoulder_drop"])
    a6 = (p["torso_width"] * p["waist_ratio"] / 2, bottom)
    a7 = (0.0, bottom)
    return Outline(
        points=[a0, a1, a2, a3, a4, a5, a6, a7],
        open_edges=[True, False, False, True, False, False, True],
        keypoints=dict(sleeve=_mid(a3, a4), shoulder=a2, waist=a6),
        params=p,
    )


def _pants(rng: np.random.Generator) -> Outline:
    """Pants: inverted V, two legs splayed from the crotch."""
    p = dict(
        length=_u(rng, 0.55, 0.66),
        waist_width=_u(rng, 0.26, 0.34),
        hip_ratio=_u(rng, 1.0, 1.1),
        hip_drop=_u(rng, 0.08, 0.14),
        rise=_u(rng, 0.20, 0.27),
        leg_width=_u(rng, 0.11, 0.15),
        splay=_u(rng, 0.02, 0.08),
    )
    top, bottom = p["length"] / 2, -p["length"] / 2
    b0 = (0.0, top)
    b1 = (p["waist_width"] / 2, top)
    b2 = (p["waist_width"] * p["hip_ratio"] / 2, top - p["hip_drop"])
    b3 = (b2[0] + p["splay"], bottom)
    b4 = (max(b3[0] - p["leg_width"], 0.035), bottom)
    b5 = (0.0, top - p["rise"])
    return Outline(
        points=[b0, b1, b2, b3, b4, b5],
        open_edges=[True, False, False, True, False],
        keypoints=dict(waist=b1, leg=_mid(b3, b4), crotch=b5),
        params=p,
    )


def _skirt(rng: np.random.Generator) -> Outline:
    """Skirt: a trapezoidal tube, open at waist and hem."""
    p = dict(
        length=_u(rng, 0.36, 0.58),
        waist_width=_u(rng, 0.28, 0.36),
        hem_width=_u(rng, 0.45, 0.64),
    )
    top, bottom = p["length"] / 2, -p["length"] / 2
    c0, c1 = (0.0, top), (p["waist_width"] / 2, top)
    c2, c3 = (p["hem_width"] / 2, bottom), (0.0, bottom)
    return Outline(
        points=[c0, c1, c2, c3],
        open_edges=[True, False, True],
        keypoints=dict(waist=c1, hem=c2),
        params=p,
    )


def _dress(rng: np.random.Generator) -> Outline:
    """Sleeveless dress: straps, fitted waist, flared skirt."""
    p = dict(
        length=_u(rng, 0.56, 0.66),
        bust_width=_u(rng, 0.28, 0.34),
        waist_ratio=_u(rng, 0.80, 0.95),
        hem_width=_u(rng, 0.46, 0.62),
        neck_width=_u(rng, 0.12, 0.16),
        neck_depth=_u(rng, 0.03, 0.07),
        strap=_u(rng, 0.04, 0.06),
        shoulder_drop=_u(rng, 0.0, 0.02),
        armhole=_u(rng, 0.13, 0.18),
        waist_line=_u(rng, 0.22, 0.30),
    )
    top, bottom = p["length"] / 2, -p["length"] / 2
    d0 = (0.0, top - p["neck_depth"])
    d1 = (p["neck_width"] / 2, top)
    d2 = (p["neck_width"] / 2 + p["strap"], top - p["shoulder_drop"])
    d3 = (p["bust_width"] / 2, top - p["armhole"])
    d4 = (p["bust_width"] * p["waist_ratio"] / 2, top - p["waist_line"])
    d5 = (p["hem_width"] / 2, bottom)
    d6 = (0.0, bottom)
    return Outline(
        points=[d0, d1, d2, d3, d4, d5, d6],
        open_edges=[True, False, True, False, False, True],
        keypoints=dict(shoulder=d2, waist=d4, hem=d5),
        params=p,
    )


def _jumpsuit(rng: np.random.Generator) -> Outline:
    """Jumpsuit: short-sleeved top joined to a pair of legs."""
    p = dict(
        length=_u(rng, 0.60, 0.67),
        torso_width=_u(rng, 0.26, 0.32),
        neck_width=_u(rng, 0.09, 0.12),
        neck_depth=_u(rng, 0.02, 0.04),
        shoulder_drop=_u(rng, 0.02, 0.03),
        sleeve_angle=math.radians(_u(rng, 25.0, 45.0)),
        sleeve_length=_u(rng, 0.10, 0.16),
        cuff_width=_u(rng, 0.07, 0.09),
        armhole=_u(rng, 0.10, 0.13),
        hip_line=_u(rng, 0.36, 0.42),  # fraction-free: metres from the top
        rise=_u(rng, 0.40, 0.46),
        leg_width=_u(rng, 0.10, 0.13),
        splay=_u(rng, 0.01, 0.05),
    )
    top, bottom = p["length"] / 2, -p["length"] / 2
    e0 = (0.0, top - p["neck_depth"])
    e1 = (p["neck_width"] / 2, top)
    e2 = (p["torso_width"] / 2, top - p["shoulder_drop"])
    c, s = math.cos(p["sleeve_angle"]), math.sin(p["sleeve_angle"])
    e3 = (e2[0] + p["sleeve_length"] * c, e2[1] - p["sleeve_length"] * s)
    e4 = (e3[0] - p["cuff_width"] * s, e3[1] - p["cuff_width"] * c)
    e5 = (p["torso_width"] / 2, top - p["shoulder_drop"] - p["armhole"])
    e6 = (p["torso_width"] / 2, top - p["hip_line"])
    e7 = (e6[0] + p["splay"], bottom)
    e8 = (max(e7[0] - p["leg_width"], 0.03), bottom)
    e9 = (0.0, top - p["rise"])
    return Outline(
        points=[e0, e1, e2, e3, e4, e5, e6, e7, e8, e9],
        open_edges=[True, False, False, True, False, False, False, True, False],
        keypoints=dict(sleeve=_mid(e3, e4), shoulder=e2, leg=_mid(e7, e8), crotch=e9),
        params=p,
    )


def _mid(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    return ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)


FAMILIES: dict[str, Callable[[np.random.Generator], Outline]] = {
    "shirt": _shirt,
    "pants": _pants,
    "skirt": _skirt,
    "dress": _dress,
    "jumpsuit": _jumpsuit,
}


# ----------------------------------------------------------------------------- garment
@dataclass
class Garment:
    """One garment instance: its canonical flat mesh and everything indexed on it.

    Attributes:
        category: one of :data:`CATEGORIES`.
        seed: the instance seed (with the category it fixes the outline).
        vertices: (N, 3) canonical flat configuration, centred at the origin.
        triangles: (M, 3) int vertex indices; front faces wind counter-clockwise seen
            from above, back faces the other way (normals point out of the garment).
        vertex_layer: (N,) FRONT, BACK or SEAM (shared by both layers).
        face_layer: (M,) FRONT or BACK.
        keypoints: name -> vertex index (on the front layer or a seam).
        mirror_index: (N,) the vertex each vertex becomes under x -> -x.
        turn_index: (N,) the vertex each vertex becomes when the garment is turned over.
        outline: (K, 2) the full outline polygon.
        params: the sampled outline parameters (metres, radians) plus ``spacing``.
        split: ``"train"`` or ``"test"`` (:func:`split_of`).
    """

    category: str
    seed: int
    vertices: np.ndarray
    triangles: np.ndarray
    vertex_layer: np.ndarray
    face_layer: np.ndarray
    keypoints: dict[str, int]
    mirror_index: np.ndarray
    turn_index: np.ndarray
    outline: np.ndarray
    params: dict[str, float] = field(default_factory=dict)
    split: str = "train"

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def size(self) -> tuple[float, float]:
        """Canonical bounding-box (width, height) in metres."""
        ext = self.vertices[:, :2].max(0) - self.vertices[:, :2].min(0)
        return float(ext[0]), float(ext[1])

    def to_obj(self) -> str:
        """Wavefront OBJ text (pybullet's loadSoftBody reads vertex order as given)."""
        lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in self.vertices]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in self.triangles]
        return "\n".join(lines) + "\n"


def split_of(category: str, seed: int) -> str:
    """The fixed split of an instance: ``"test"`` for ~20 % of seeds, else ``"train"``."""
    digest = hashlib.blake2b(f"{category}:{seed}".encode(), digest_size=8).digest()
    return "test" if int.from_bytes(digest, "little") / 2**64 < TEST_FRACTION else "train"


def seeds_for_split(category: str, split: str, n: int, start: int = 0) -> list[int]:
    """The first ``n`` instance seeds >= ``start`` that belong to ``split``."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', not {split!r}")
    out, s = [], start
    while len(out) < n:
        if split_of(category, s) == split:
            out.append(s)
        s += 1
    return out


def sample_outline(category: str, seed: int) -> Outline:
    """Sample the outline of instance ``seed`` of ``category`` (scaled under 0.7 m)."""
    if category not in FAMILIES:
        raise KeyError(f"unknown garment category {category!r} (known: {', '.join(CATEGORIES)})")
    rng = np.random.default_rng([CATEGORIES.index(category), seed])
    outline = FAMILIES[category](rng)
    poly, _ = outline.polygon()
    ext = float((poly.max(0) - poly.min(0)).max())
    if ext > MAX_EXTENT:  # keep every garment under the paper's 0.7 m
        k = MAX_EXTENT / ext
        outline.points = [(x * k, y * k) for x, y in outline.points]
        outline.keypoints = {n: (x * k, y * k) for n, (x, y) in outline.keypoints.items()}
        outline.params["scale"] = k
    return outline


_CACHE: dict[tuple[str, int, int], Garment] = {}


def make_garment(category: str, seed: int, vertex_budget: int = 480) -> Garment:
    """Build instance ``seed`` of ``category`` with at most ``vertex_budget`` vertices.

    Meshing takes ~0.1-0.2 s, so instances are cached per process; callers get a copy.
    """
    key = (category, int(seed), int(vertex_budget))
    if key not in _CACHE:
        _CACHE[key] = _build_garment(category, seed, vertex_budget)
    return copy.deepcopy(_CACHE[key])


def _build_garment(category: str, seed: int, vertex_budget: int) -> Garment:
    outline = sample_outline(category, seed)
    poly, open_flags = outline.polygon()
    area = _polygon_area(poly)
    # Vertices ~ 2 * area / h^2 (two layers); bisect h so the count lands under budget.
    lo, hi = math.sqrt(2 * area / (vertex_budget * 1.6)), math.sqrt(2 * area / (vertex_budget * 0.5))
    best = None
    for _ in range(11):
        h = (lo + hi) / 2
        mesh = _two_layer_mesh(poly, open_flags, h)
        if len(mesh[0]) > vertex_budget:
            lo = h
        else:
            hi, best = h, (h, mesh)
    if best is None:
        best = (hi, _two_layer_mesh(poly, open_flags, hi))
    h, (verts, tris, vlayer, flayer, mirror, turn) = best
    # Centre the bounding box at the origin (x is already symmetric).
    cy = (verts[:, 1].max() + verts[:, 1].min()) / 2
    verts[:, 1] -= cy
    poly = poly - np.array([0.0, cy])
    keypoints = _keypoint_vertices(outline, verts, vlayer, np.array([0.0, cy]))
    params = dict(outline.params, spacing=h)
    return Garment(
        category=category,
        seed=seed,
        vertices=verts,
        triangles=tris,
        vertex_layer=vlayer,
        face_layer=flayer,
        keypoints=keypoints,
        mirror_index=mirror,
        turn_index=turn,
        outline=poly,
        params=params,
        split=split_of(category, seed),
    )


# ------------------------------------------------------------------------------ meshing
def _polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def _inside(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test, vectorised over points."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    ax, ay = poly[:, 0][None], poly[:, 1][None]
    bx, by = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    cond = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = ax + (y - ay) * (bx - ax) / (by - ay)
    return (cond & (x < xint)).sum(1) % 2 == 1


def _nearest_on_outline(poly: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest outline point, its distance and the edge index, for each point."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = ((pts[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12)[None]
    t = np.clip(t, 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(pts[:, None] - proj, axis=-1)
    k = d.argmin(1)
    idx = np.arange(len(pts))
    return proj[idx, k], d[idx, k], k


def _mirror_closed(tris: np.ndarray, kj: np.ndarray) -> np.ndarray:
    """The triangles whose mirror image (grid k -> -k) is among them too."""
    keys = [frozenset((int(kj[v, 0]), int(kj[v, 1])) for v in t) for t in tris]
    present = set(keys)
    mirrored = [frozenset((-k, j) for k, j in key) for key in keys]
    keep = np.array([m in present for m in mirrored], dtype=bool)
    return tris[keep]


def _grid_mesh(poly: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mirror-symmetric triangle grid clipped to ``poly``; returns 2D verts, tris, grid (k, j)."""
    xmax = poly[:, 0].max()
    ymin, ymax = poly[:, 1].min(), poly[:, 1].max()
    kmax = int(math.ceil(xmax / h)) + 1
    jmax = int(math.ceil((ymax - ymin) / h)) + 1
    ks = np.arange(-kmax, kmax + 1)
    js = np.arange(0, jmax + 1)
    K, J = np.meshgrid(ks, js, indexing="ij")
    nk, nj = len(ks), len(js)
    vid = lambda ki, ji: ki * nj + ji  # noqa: E731  (flat index into the grid)
    tris = []
    for ki in range(nk - 1):
        right_side = ks[ki] >= 0  # cell spans [k h, (k+1) h]; its mirror uses the other diagonal
        for ji in range(nj - 1):
            v00, v10, v01, v11 = vid(ki, ji), vid(ki + 1, ji), vid(ki, ji + 1), vid(ki + 1, ji + 1)
            if right_side:
                tris += [(v00, v10, v11), (v00, v11, v01)]
            else:
                tris += [(v00, v10, v01), (v10, v11, v01)]
    tris = np.asarray(tris)
    grid_xy = np.stack([K.ravel() * h, ymin + J.ravel() * h], axis=1)
    # Centroids from integer grid sums, |x| taken before scaling: a triangle and its mirror
    # get bit-identical inside tests (float means differed in the last bit on an edge).
    ksum = np.abs(K.ravel()[tris].sum(1))
    jsum = J.ravel()[tris].sum(1)
    cent = np.stack([ksum * h / 3.0, ymin + jsum * h / 3.0], axis=1)
    keep = _inside(poly, cent)
    tris = tris[keep]
    used = np.unique(tris)
    remap = -np.ones(len(grid_xy), dtype=int)
    remap[used] = np.arange(len(used))
    kj = np.stack([K.ravel(), J.ravel()], axis=1)[used]
    return grid_xy[used].copy(), remap[tris], kj


def vertex_fans(tris: np.ndarray, n: int) -> list[list[list[int]]]:
    """Per vertex, its incident triangles grouped into edge-connected fans.

    A vertex with more than one fan is a "bowtie" (faces touching at a point only);
    pybullet's ``loadSoftBody`` was seen to hang on such meshes (and on unused vertices).
    """
    inc: list[list[int]] = [[] for _ in range(n)]
    for t, tri in enumerate(tris):
        for v in tri:
            inc[int(v)].append(t)
    out = []
    for v in range(n):
        ts = inc[v]
        parent = {t: t for t in ts}

        def find(x: int) -> int:
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        others = {t: set(map(int, tris[t])) - {v} for t in ts}
        for i, a in enumerate(ts):
            for b in ts[i + 1:]:
                if others[a] & others[b]:  # share an edge through v
                    parent[find(a)] = find(b)
        groups: dict[int, list[int]] = {}
        for t in ts:
            groups.setdefault(find(t), []).append(t)
        out.append(sorted(groups.values(), key=lambda g: (-len(g), min(g))))
    return out


def _drop_bowties(xy: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Remove the smaller fans at every bowtie vertex until none is left."""
    while True:
        fans = vertex_fans(tris, len(xy))
        drop = {t for f in fans if len(f) > 1 for g in f[1:] for t in g}
        if not drop:
            return tris
        tris = tris[[t for t in range(len(tris)) if t not in drop]]


def _boundary_vertices(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundary vertices and boundary edges (edges used by exactly one triangle)."""
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    bedges = uniq[counts == 1]
    return np.unique(bedges), bedges


def _two_layer_mesh(poly: np.ndarray, open_flags: np.ndarray, h: float):
    """Mesh one layer, snap its boundary to the outline, and build front + back layers."""
    xy, tris, kj = _grid_mesh(poly, h)
    tris = _drop_bowties(xy, tris)
    n = len(xy)
    boundary, _ = _boundary_vertices(tris)
    # Snap boundary vertices onto the outline (computed on |x| so it stays symmetric).
    pts = xy[boundary].copy()
    sign = np.where(pts[:, 0] < 0, -1.0, 1.0)
    pts[:, 0] = np.abs(pts[:, 0])
    proj, dist, _ = _nearest_on_outline(poly, pts)
    move = dist < 0.75 * h
    proj[:, 0] *= sign
    on_axis = kj[boundary, 0] == 0
    proj[on_axis, 0] = 0.0
    orig = xy.copy()
    xy[boundary[move]] = proj[move]
    # Two vertices snapped onto (nearly) one outline point would make a near-zero spring:
    # those keep their grid positions.
    bxy = xy[boundary]
    dd = np.linalg.norm(bxy[:, None] - bxy[None], axis=-1)
    np.fill_diagonal(dd, np.inf)
    crowded = boundary[(dd < 0.25 * h).any(1)]
    xy[crowded] = orig[crowded]
    # Snapping can flatten a corner triangle (all three vertices on one outline edge):
    # drop those slivers, any bowtie that leaves, and any vertex left without a triangle.
    d1, d2 = xy[tris[:, 1]] - xy[tris[:, 0]], xy[tris[:, 2]] - xy[tris[:, 0]]
    area2 = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    tris = tris[np.abs(area2) > 0.1 * h * h]
    # Dropping slivers and bowties decides per triangle on floats, so a triangle and its
    # mirror can disagree in the last bit: keep only triangles whose mirror survives too,
    # until that is stable (the mirror correspondence needs an exactly symmetric mesh).
    for _ in range(10):
        dropped = _drop_bowties(xy, tris)
        kept = _mirror_closed(dropped, kj)
        if len(kept) == len(tris):
            break
        tris = kept
    used = np.unique(tris)
    remap = -np.ones(n, dtype=int)
    remap[used] = np.arange(len(used))
    tris, xy, kj = remap[tris], xy[used], kj[used]
    n = len(xy)
    boundary, bedges = _boundary_vertices(tris)
    # Vertices on an opening are split between the layers; the rest are shared seams.
    pts = np.abs(xy[boundary])
    pts[:, 1] = xy[boundary, 1]
    _, _, edge = _nearest_on_outline(poly, pts)
    shared = np.zeros(n, dtype=bool)
    shared[boundary] = ~open_flags[edge]
    # A seam vertex needs a seam edge to a neighbour, or the layers would meet at a
    # point (a bowtie in the two-layer mesh): such vertices open up instead.
    seam_edge = shared[bedges[:, 0]] & shared[bedges[:, 1]]
    has_seam = np.zeros(n, dtype=bool)
    has_seam[bedges[seam_edge].ravel()] = True
    shared &= has_seam
    # Mirror within one layer via grid coordinates (k, j) -> (-k, j).
    lookup = {(int(k), int(j)): i for i, (k, j) in enumerate(kj)}
    mirror2d = np.array([lookup[(-int(k), int(j))] for k, j in kj])
    # Layout: indices 0..n-1 the front layer (incl. seams), then the back-only vertices.
    back_only = np.flatnonzero(~shared)
    back_index = np.arange(n)
    back_index[back_only] = n + np.arange(len(back_only))
    verts = np.zeros((n + len(back_only), 3))
    verts[:n, :2] = xy
    verts[:n, 2] = np.where(shared, LAYER_GAP / 2, LAYER_GAP)
    verts[n:, :2] = xy[back_only]
    verts[n:, 2] = 0.0
    vlayer = np.full(len(verts), FRONT)
    vlayer[:n][shared] = SEAM
    vlayer[n:] = BACK
    # Front faces counter-clockwise from above (grid order already is); back reversed.
    d1, d2 = xy[tris[:, 1]] - xy[tris[:, 0]], xy[tris[:, 2]] - xy[tris[:, 0]]
    area2 = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    front = np.where((area2 < 0)[:, None], tris[:, [0, 2, 1]], tris)
    back = back_index[front][:, [0, 2, 1]]
    # A face whose corners are all seam vertices exists once (the layers meet there);
    # a second, reversed copy would make a non-manifold double face.
    back = back[~shared[front].all(1)]
    all_tris = np.concatenate([front, back]).astype(np.int64)
    flayer = np.concatenate([np.full(len(front), FRONT), np.full(len(back), BACK)])
    mirror = np.zeros(len(verts), dtype=np.int64)
    mirror[:n] = mirror2d
    mirror[n:] = back_index[mirror2d[back_only]]
    twin = np.arange(len(verts))  # the same grid point on the other layer (a seam is its own)
    twin[back_only], twin[n + np.arange(len(back_only))] = n + np.arange(len(back_only)), back_only
    return verts, all_tris, vlayer, flayer, mirror, twin[mirror]


def _keypoint_vertices(
    outline: Outline, verts: np.ndarray, vlayer: np.ndarray, shift: np.ndarray
) -> dict[str, int]:
    """Name -> nearest front/seam vertex, with left (-x) and right (+x) versions."""
    cand = np.flatnonzero(vlayer != BACK)
    out: dict[str, int] = {}
    for name, (x, y) in outline.keypoints.items():
        sides = {"": (x, y)} if abs(x) < 1e-9 else {"left_": (-x, y), "right_": (x, y)}
        for prefix, (px, py) in sides.items():
            d = np.hypot(verts[cand, 0] - px, verts[cand, 1] - (py - shift[1]))
            out[prefix + name] = int(cand[d.argmin()])
    return out
