"""Garment keypoints from one top-down observation: a deformable template and a learned model.

Keypoints are named per category (:data:`KEYPOINT_NAMES`, the simulator's names): a
``left_`` prefix means the ``-x`` side of the garment in its own frame, i.e. the viewer's
left when the garment lies front up with its top (neck, waist band) up the image.

Two detectors live here, both pure functions of images (the skill in
``funnels.skills.keypoints`` adds the observation, depth lifting and the blackboard):

* **Template** (:func:`fit_template`): the category's canonical outline, as the procedural
  family that generates the simulator's garments (``robots/sim/garments.py``), fitted to
  the observed cloth mask: pose (x, y, theta) first, then the family's shape parameters,
  then each side's parameters on their own (a canonicalized garment is rarely exactly
  symmetric). The keypoints of the fitted outline are carried over. No training; works
  for unseen instances because they come from the same family. It assumes the garment is
  canonicalized and front up, as canonicalized-alignment leaves it.
* **Learned** (:class:`KeypointModel`, :func:`train_keypoints`): the paper's detector, a
  torchvision DeepLabv3 (MobileNetV3-Large backbone, ASPP head slimmed to 64 channels so
  the checkpoint stays small) with one heatmap channel per keypoint, trained from
  scratch (no downloaded weights) on simulator renders with coverage >= 60 %. Its input
  is the square crop around the cloth mask resized to 128 x 128 (as the policy's views
  crop to the cloth), so the garment fills the network's view; errors are reported in
  pixels of the full camera image at 128 px, the unit of the paper's 5/128 px.

Plausibility (:func:`check_keypoints`) compares any detector's keypoints with the
category's reference layout (the template's mean instance): all present, on the cloth,
no left/right pair swapped or crossing, distances near the template's.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from funnels.robots.base import CameraModel

KEYPOINT_NAMES: dict[str, tuple[str, ...]] = {
    "shirt": ("left_sleeve", "right_sleeve", "left_shoulder", "right_shoulder", "left_waist", "right_waist"),
    "pants": ("left_waist", "right_waist", "left_leg", "right_leg", "crotch"),
    "skirt": ("left_waist", "right_waist", "left_hem", "right_hem"),
    "dress": ("left_shoulder", "right_shoulder", "left_waist", "right_waist", "left_hem", "right_hem"),
    "jumpsuit": ("left_sleeve", "right_sleeve", "left_shoulder", "right_shoulder", "left_leg", "right_leg",
                 "crotch"),
}
"""Keypoint names per category, in the simulator's order (``robots/sim/garments.py``)."""


class KeypointError(ValueError):
    """Keypoints are missing or implausible; the message says which and why."""


def names_for(category: str) -> tuple[str, ...]:
    """The keypoint names of ``category``; ``KeypointError`` naming the known ones if unknown."""
    if category not in KEYPOINT_NAMES:
        raise KeypointError(f"no keypoints are defined for category {category!r} "
                            f"(known: {', '.join(KEYPOINT_NAMES)})")
    return KEYPOINT_NAMES[category]


def mirror_name(name: str) -> str:
    """``left_x`` <-> ``right_x``; names on the axis (``crotch``) stay."""
    if name.startswith("left_"):
        return "right_" + name[5:]
    if name.startswith("right_"):
        return "left_" + name[6:]
    return name


# ============================================================================ template
class _Draws:
    """Stands in for the ``numpy.random.Generator`` a garment family draws from.

    Each ``uniform(lo, hi)`` call is answered with ``lo + u[i] (hi - lo)`` (``u`` in
    [0, 1] spans the family's range; outside it extrapolates) and its range recorded,
    which turns the simulator's random family into a deterministic shape model.
    """

    def __init__(self, u: Sequence[float] | None = None) -> None:
        self.u = u
        self.ranges: list[tuple[float, float]] = []

    def uniform(self, lo: float, hi: float) -> float:
        i = len(self.ranges)
        self.ranges.append((float(lo), float(hi)))
        return float(lo) + (0.5 if self.u is None else float(self.u[i])) * (float(hi) - float(lo))


@dataclass(frozen=True)
class OutlineShape:
    """One outline of a category's family in the garment frame (metres).

    Attributes:
        polygon: (K, 2) closed outline.
        keypoints: name -> (x, y).
    """

    polygon: NDArray[np.float64]
    keypoints: dict[str, tuple[float, float]]


class GarmentTemplate:
    """A category's deformable template: its procedural outline family with every random
    draw made a parameter ``u`` in [0, 1] (0.5: the mean instance).

    Args:
        category: a garment category of ``robots/sim/garments.py``.
    """

    def __init__(self, category: str) -> None:
        from funnels.robots.sim import garments  # procedural geometry only: no physics

        names_for(category)
        if category not in garments.FAMILIES:
            raise KeypointError(f"the simulator has no outline family for {category!r}")
        self.category = category
        self._family = garments.FAMILIES[category]
        self._max_extent = garments.MAX_EXTENT
        probe = _Draws()
        self._family(probe)
        self.n_params = len(probe.ranges)
        self.mean = self.shape(np.full(self.n_params, 0.5))

    def shape(self, right: NDArray[np.float64], left: NDArray[np.float64] | None = None) -> OutlineShape:
        """The outline with right-side parameters ``right`` and left-side ``left``.

        With ``left`` None the outline is symmetric (as every simulated instance is);
        otherwise the left half is the mirror of the outline drawn with ``left``, joined
        to the right half at the axis points. Like ``sample_outline``, outlines wider or
        taller than the family's maximum extent are scaled down to it.
        """
        r = self._family(_Draws(right))
        right_pts = np.asarray(r.points, dtype=np.float64)
        kps: dict[str, tuple[float, float]] = {}
        if left is None:
            l_pts, l_kps = right_pts, r.keypoints
        else:
            lo = self._family(_Draws(left))
            l_pts, l_kps = np.asarray(lo.points, dtype=np.float64), lo.keypoints
        poly = np.concatenate([right_pts, l_pts[-2:0:-1] * np.array([-1.0, 1.0])])
        for name, (x, y) in r.keypoints.items():
            if abs(x) < 1e-9:
                kps[name] = (0.0, y)
            else:
                kps["right_" + name] = (x, y)
                lx, ly = l_kps[name]
                kps["left_" + name] = (-lx, ly)
        ext = float((poly.max(0) - poly.min(0)).max())
        if ext > self._max_extent:
            k = self._max_extent / ext
            poly = poly * k
            kps = {n: (x * k, y * k) for n, (x, y) in kps.items()}
        # Hang the outline from its top edge: the families centre it vertically, so a
        # longer body would also raise the shoulders, and a fit that has the shoulders
        # right could not shorten the body without moving the pose too (it stalled there).
        top = float(poly[:, 1].max())
        return OutlineShape(poly - np.array([0.0, top]), {n: (x, y - top) for n, (x, y) in kps.items()})

    def reference(self) -> tuple[tuple[str, ...], NDArray[np.float64]]:
        """The mean instance's keypoints (names in :data:`KEYPOINT_NAMES` order, (K, 2) m)."""
        names = names_for(self.category)
        return names, np.array([self.mean.keypoints[n] for n in names])


@dataclass
class TemplateFit:
    """The result of :func:`fit_template`.

    Attributes:
        pose: (x, y, theta) of the garment frame in the table frame.
        right / left: the fitted family parameters of each side.
        shape: the fitted outline (garment frame).
        keypoints_xy: name -> table-frame (x, y) of each keypoint of the fitted outline.
        pixels: name -> (col, row) of each keypoint in the mask's image.
        iou: IoU of the fitted outline's mask with the observed mask.
        evaluations: how many outlines were rendered.
    """

    pose: tuple[float, float, float]
    right: NDArray[np.float64]
    left: NDArray[np.float64]
    shape: OutlineShape
    keypoints_xy: dict[str, tuple[float, float]]
    pixels: dict[str, tuple[float, float]]
    iou: float
    evaluations: int


class _MaskScorer:
    """Soft IoU of a table-frame polygon, rendered anti-aliased, with the observed mask.

    The mask is cropped to the cloth and downscaled so the garment spans about
    ``work_px`` pixels: fitting cost stays fixed whatever the camera resolution.
    """

    def __init__(self, mask: NDArray[np.bool_], camera: CameraModel, height: float, work_px: int) -> None:
        rows, cols = np.nonzero(mask)
        if len(rows) == 0:
            raise KeypointError("the cloth mask is empty: no garment in view")
        nr, nc = int(rows.max() - rows.min()) + 1, int(cols.max() - cols.min()) + 1
        span = max(nr, nc)
        self.scale = min(1.0, work_px / span)
        pad = int(0.3 * span) + 2
        self.r0, self.c0 = int(rows.min()) - pad, int(cols.min()) - pad
        # Crop with zero padding (the cloth may touch the image border).
        crop = np.zeros((nr + 2 * pad, nc + 2 * pad), np.uint8)
        crop[pad:pad + nr, pad:pad + nc] = mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
        h, w = int(math.ceil(crop.shape[0] * self.scale)), int(math.ceil(crop.shape[1] * self.scale))
        self.obs = cv2.resize(crop.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        self.obs_sum = float(self.obs.sum())
        self.camera = camera
        self.height = height
        self.canvas = np.zeros((h, w), np.uint8)
        self.evaluations = 0

    def to_work(self, uv: NDArray[np.float64]) -> NDArray[np.float64]:
        """Image pixels (col, row) -> working-crop pixels."""
        return (uv - np.array([self.c0, self.r0])) * self.scale

    def pixels(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """Table-frame (x, y) at the cloth's height -> image pixels (col, row)."""
        return self.camera.table_to_pixel(np.c_[xy, np.full(len(xy), self.height)])

    def score(self, polygon_xy: NDArray[np.float64]) -> float:
        self.evaluations += 1
        uv = self.to_work(self.pixels(polygon_xy))
        self.canvas[:] = 0
        # 3 fractional bits + anti-aliasing: the score moves smoothly with the outline.
        cv2.fillPoly(self.canvas, [np.round(uv * 8).astype(np.int32)], 255, lineType=cv2.LINE_AA, shift=3)
        tmpl = self.canvas.astype(np.float32) * (1.0 / 255.0)
        inter = float(np.minimum(tmpl, self.obs).sum())
        return inter / max(float(tmpl.sum()) + self.obs_sum - inter, 1e-9)


def _pattern_search(f: Callable[[NDArray[np.float64]], float], x0: NDArray[np.float64],
                    steps: NDArray[np.float64], *, min_step: float = 0.05, lo: float = -np.inf,
                    hi: float = np.inf, free: int = 0, max_evals: int = 4000) -> tuple[NDArray[np.float64], float]:
    """Maximise ``f`` by compass search: try +-step on each coordinate, keep what helps,
    halve the steps when nothing does, stop when they shrink by ``min_step``.

    Derivative-free and deterministic (the soft IoU has no usable gradient and scipy is
    not a dependency). Coordinates from ``free`` on are clipped to [lo, hi].
    """
    x, best = x0.astype(np.float64).copy(), f(x0)
    step = steps.astype(np.float64).copy()
    final = step * min_step
    evals = 1
    while np.any(step > final) and evals < max_evals:
        improved = False
        for i in range(len(x)):
            if step[i] <= final[i]:
                continue
            for sign in (1.0, -1.0):
                cand = x.copy()
                cand[i] += sign * step[i]
                if i >= free:
                    cand[i] = min(max(cand[i], lo), hi)
                val = f(cand)
                evals += 1
                if val > best + 1e-7:
                    x, best, improved = cand, val, True
                    break
        if not improved:
            step *= 0.5
    return x, best


def _evolve(f: Callable[[NDArray[np.float64]], float], x0: NDArray[np.float64], scales: NDArray[np.float64], *,
            evaluations: int, lo: float, hi: float, free: int, seed: int = 0) -> tuple[NDArray[np.float64], float]:
    """Maximise ``f`` with a (1+1) evolution strategy and the 1/5th success rule.

    Random directions move coupled coordinates together (a longer body *and* a shift
    along it), where :func:`_pattern_search`, one coordinate at a time, stalls. Seeded,
    so deterministic. Coordinates from ``free`` on are clipped to [lo, hi].
    """
    rng = np.random.default_rng(seed)
    x, best = x0.copy(), f(x0)
    sigma = 1.0
    for _ in range(evaluations):
        cand = x + sigma * scales * rng.standard_normal(len(x))
        cand[free:] = np.clip(cand[free:], lo, hi)
        val = f(cand)
        if val > best:
            x, best = cand, val
            sigma *= math.exp(1 / 3)
        else:
            sigma *= math.exp(-1 / 12)
        sigma = min(max(sigma, 0.02), 2.0)
    return x, best


def fit_template(
    mask: NDArray[np.bool_],
    camera: CameraModel,
    category: str,
    *,
    height: float = 0.02,
    template: GarmentTemplate | None = None,
    work_px: int = 256,
    angles: int = 8,
    asymmetric: bool = True,
    extrapolate: float = 0.25,
    evolve: int = 600,
) -> TemplateFit:
    """Register the category's template to a cloth mask and carry its keypoints over.

    Three stages maximising the soft IoU of the rendered outline with the mask: (1) the
    mean outline's pose from ``angles`` starting headings around the mask's centroid
    (compass search); (2) pose and the family's shape parameters together (compass
    search, ``evolve`` steps of an evolution strategy for the coupled directions it
    misses, compass again); (3) with ``asymmetric``, pose and each side's parameters
    separately (compass search).

    Args:
        mask: (H, W) cloth mask of a canonicalized garment.
        camera: the camera the mask was seen by (pixels <-> table).
        category: the garment's category.
        height: the cloth's height above the table (m) the outline is drawn at.
        template: a prebuilt template (default: built for ``category``).
        work_px: the cloth's longest side in the working crop (pixels); larger is slower.
            At 160 px, 2 of 24 unseen shirts had a keypoint over 3 cm off; at 256 (about
            native in a 480 px image) none, at 0.4 s per fit (measured).
        angles: starting headings tried in stage 1.
        asymmetric: fit left and right sides separately in stage 3.
        extrapolate: how far beyond the family's range (in units of it) parameters may go.
        evolve: evolution-strategy evaluations in stage 2 (0: none).

    Returns:
        The :class:`TemplateFit`.
    """
    tmpl = template or GarmentTemplate(category)
    scorer = _MaskScorer(np.asarray(mask, bool), camera, height, work_px)
    rows, cols = np.nonzero(mask)
    centre = camera.pixel_to_table(np.array([[cols.mean(), rows.mean()]]))[0, :2]
    mean_poly = tmpl.mean.polygon
    offset = mean_poly.mean(0)  # the outline's vertex mean sits near the mask's centroid

    def placed(poly: NDArray[np.float64], pose: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return poly @ np.array([[c, s], [-s, c]]) + pose[:2]

    def pose_score(pose: NDArray[np.float64]) -> float:
        return scorer.score(placed(mean_poly, pose))

    # Stage 1: heading (and position) of the mean outline.
    starts = []
    for k in range(angles):
        theta = 2 * math.pi * k / angles
        c, s = math.cos(theta), math.sin(theta)
        p0 = np.r_[centre - np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]]), theta]
        starts.append(_pattern_search(pose_score, p0, np.array([0.04, 0.04, 0.2]), min_step=0.1))
    pose, _ = max(starts, key=lambda t: t[1])
    pose, _ = _pattern_search(pose_score, pose, np.array([0.02, 0.02, 0.1]), min_step=0.05)

    n = tmpl.n_params
    lo, hi = -extrapolate, 1.0 + extrapolate

    # Stage 2: symmetric shape and pose.
    def sym_score(z: NDArray[np.float64]) -> float:
        return scorer.score(placed(tmpl.shape(z[3:]).polygon, z[:3]))

    z0 = np.r_[pose, np.full(n, 0.5)]
    z, _ = _pattern_search(sym_score, z0, np.r_[0.01, 0.01, 0.05, np.full(n, 0.25)], min_step=0.04,
                           lo=lo, hi=hi, free=3)
    z, _ = _evolve(sym_score, z, np.r_[0.005, 0.005, 0.02, np.full(n, 0.08)], evaluations=evolve, lo=lo, hi=hi,
                   free=3)
    z, _ = _pattern_search(sym_score, z, np.r_[0.004, 0.004, 0.02, np.full(n, 0.05)], min_step=0.1,
                           lo=lo, hi=hi, free=3)
    right = left = z[3:]
    pose = z[:3]
    # Stage 3: each side on its own.
    if asymmetric:
        def asym_score(w: NDArray[np.float64]) -> float:
            return scorer.score(placed(tmpl.shape(w[3:3 + n], w[3 + n:]).polygon, w[:3]))

        w0 = np.r_[pose, right, left]
        w, _ = _pattern_search(asym_score, w0, np.r_[0.005, 0.005, 0.02, np.full(2 * n, 0.1)], min_step=0.1,
                               lo=lo, hi=hi, free=3)
        pose, right, left = w[:3], w[3:3 + n], w[3 + n:]
    shape = tmpl.shape(right, left if asymmetric else None)
    names = names_for(category)
    kp = placed(np.array([shape.keypoints[nm] for nm in names]), pose)
    uv = scorer.pixels(kp)
    iou = _hard_iou(np.asarray(mask, bool), scorer.pixels(placed(shape.polygon, pose)))
    return TemplateFit(
        pose=(float(pose[0]), float(pose[1]), float(pose[2])),
        right=np.asarray(right, float), left=np.asarray(left, float), shape=shape,
        keypoints_xy={nm: (float(a), float(b)) for nm, (a, b) in zip(names, kp)},
        pixels={nm: (float(a), float(b)) for nm, (a, b) in zip(names, uv)},
        iou=iou, evaluations=scorer.evaluations,
    )


def _hard_iou(mask: NDArray[np.bool_], polygon_uv: NDArray[np.float64]) -> float:
    drawn = np.zeros(mask.shape, np.uint8)
    cv2.fillPoly(drawn, [np.round(polygon_uv * 8).astype(np.int32)], 1, shift=3)
    d = drawn.astype(bool)
    union = np.logical_or(d, mask).sum()
    return float(np.logical_and(d, mask).sum() / union) if union else 0.0


def snap_to_mask(uv: NDArray[np.float64], mask: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Move each pixel (col, row) that is off the cloth to the nearest cloth pixel.

    Returns the snapped pixels (N, 2) and how far each moved (N,), in pixels. Pixels
    already on the cloth are left where they are.
    """
    uv = np.atleast_2d(np.asarray(uv, dtype=np.float64))
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        raise KeypointError("the cloth mask is empty: no garment in view")
    h, w = mask.shape
    out, moved = uv.copy(), np.zeros(len(uv))
    for k, (u, v) in enumerate(uv):
        c, r = int(round(u)), int(round(v))
        if 0 <= r < h and 0 <= c < w and mask[r, c]:
            continue
        d2 = (cols - u) ** 2 + (rows - v) ** 2
        i = int(np.argmin(d2))
        out[k] = (cols[i], rows[i])
        moved[k] = math.sqrt(float(d2[i]))
    return out, moved


def outward_normals(polygon: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit outward normals (N, 2) of a closed polygon at points on (or near) its outline:
    the mean normal of the edges within a hair of the point, so a corner gets its bisector."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    length = np.maximum(np.linalg.norm(ab, axis=1), 1e-12)
    area2 = float(np.dot(a[:, 0], b[:, 1]) - np.dot(a[:, 1], b[:, 0]))
    # (dy, -dx) points outward for a counter-clockwise outline.
    normal = np.stack([ab[:, 1], -ab[:, 0]], axis=1) / length[:, None] * (1.0 if area2 > 0 else -1.0)
    out = np.zeros((len(points), 2))
    for k, p in enumerate(np.atleast_2d(points)):
        t = np.clip(((p - a) * ab).sum(1) / length**2, 0.0, 1.0)
        d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
        near = d <= d.min() + 1e-3 * float(length.mean())
        n = normal[near].sum(0)
        out[k] = n / max(float(np.linalg.norm(n)), 1e-12)
    return out


def snap_along_normals(uv: NDArray[np.float64], normals: NDArray[np.float64], mask: NDArray[np.bool_], *,
                       reach: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Move each pixel along its outward normal (image directions) to the cloth's edge.

    An active-shape-model profile search: along the line ``uv + t n``, ``|t| <= reach``
    pixels, take the crossing from cloth to table nearest to ``t = 0``; the template's
    corners and cuffs are sharper than settled cloth, so the nearest cloth pixel would
    slide sideways off them, while the normal keeps to the part. Points with no crossing
    in reach fall back to :func:`snap_to_mask`.

    Returns the snapped pixels (N, 2) and how far each moved (N,), in pixels.
    """
    uv = np.atleast_2d(np.asarray(uv, dtype=np.float64))
    h, w = mask.shape
    ts = np.arange(-reach, reach + 0.5, 0.5)
    out, moved = uv.copy(), np.zeros(len(uv))
    fallback = []
    for k, (p, n) in enumerate(zip(uv, normals)):
        pts = p[None] + ts[:, None] * n[None]
        c = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
        r = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
        inside = mask[r, c]
        edge = np.flatnonzero(inside[:-1] & ~inside[1:])  # last cloth sample before the table
        if len(edge) == 0:
            fallback.append(k)
            continue
        j = edge[np.argmin(np.abs(ts[edge]))]
        out[k] = (c[j], r[j])
        moved[k] = abs(float(ts[j]))
    if fallback:
        out[fallback], moved[fallback] = snap_to_mask(uv[fallback], mask)
    return out, moved


# ========================================================================= plausibility
@dataclass(frozen=True)
class Plausibility:
    """Limits of :func:`check_keypoints` (fractions are of the reference's size
    ``sqrt(w h)`` of its keypoints' bounding box; pixels are of the mask's image).

    Attributes:
        off_mask_px: farthest a keypoint may lie from the cloth mask.
        max_residual: largest distance of one keypoint from the reference layout fitted
            to all keypoints (rotation, translation and scale). Measured on simulated
            shirts' true keypoints: at most 0.09 canonical, 0.10 after an easy-task drag;
            a sleeve exchanged with its shoulder is 0.4.
        scale_range: allowed size of the keypoints relative to the reference (measured:
            0.88-1.06).
    """

    off_mask_px: float = 6.0
    max_residual: float = 0.2
    scale_range: tuple[float, float] = (0.6, 1.6)


def _similarity(src: NDArray[np.float64], dst: NDArray[np.float64]) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
    """Least-squares rotation, scale and translation taking ``src`` onto ``dst`` (Umeyama,
    reflections excluded): returns (R 2x2, s, t)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sv, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    rot = u @ d @ vt
    var = float((a**2).sum())
    s = float((sv * np.diag(d)).sum() / var) if var > 0 else 1.0
    return rot, s, md - s * rot @ ms


def check_keypoints(
    names: Sequence[str],
    xy: NDArray[np.float64],
    reference: NDArray[np.float64],
    *,
    pixels: NDArray[np.float64] | None = None,
    mask: NDArray[np.bool_] | None = None,
    limits: Plausibility = Plausibility(),
) -> dict[str, float]:
    """Raise :class:`KeypointError` unless the keypoints could be a canonicalized garment's.

    The garment's frame is fitted to the midpoints of the left/right pairs (and the
    points on the axis), which do not change when a pair is exchanged; in that frame
    every ``left_`` keypoint must lie left of its ``right_`` twin (all the wrong way:
    swapped; some: crossing). Then the reference fitted to all keypoints must be close
    to each one and of a plausible size.

    Args:
        names: keypoint names, in the order of ``xy`` and ``reference``.
        xy: (K, 2) detected keypoints in the table frame (m).
        reference: (K, 2) the category's reference layout in the garment frame (m).
        pixels: (K, 2) the keypoints in the image of ``mask`` (for the on-cloth check).
        mask: the cloth mask (H, W).
        limits: the thresholds.

    Returns:
        Diagnostics: ``residual`` (worst, fraction of size) and ``scale``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    bad = [n for n, p in zip(names, xy) if not np.all(np.isfinite(p))]
    if bad:
        raise KeypointError(f"keypoints missing: {', '.join(bad)}")
    if pixels is not None and mask is not None:
        rows, cols = np.nonzero(mask)
        if len(rows) == 0:
            raise KeypointError("the cloth mask is empty: no garment in view")
        for n, (u, v) in zip(names, np.asarray(pixels, dtype=np.float64)):
            d = math.sqrt(float(((cols - u) ** 2 + (rows - v) ** 2).min()))
            if d > limits.off_mask_px:
                raise KeypointError(f"{n} is off the cloth ({d:.0f} px from the mask at ({u:.0f}, {v:.0f}))")
    index = {n: i for i, n in enumerate(names)}
    pairs = [(index[n], index[mirror_name(n)]) for n in names if n.startswith("left_") and mirror_name(n) in index]
    axis = [index[n] for n in names if mirror_name(n) == n]

    def anchors(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array([(p[i] + p[j]) / 2 for i, j in pairs] + [p[i] for i in axis])

    ext = reference.max(0) - reference.min(0)
    size = math.sqrt(max(float(ext[0] * ext[1]), 1e-12))
    lo, hi = limits.scale_range
    if pairs:
        rot, s, t = _similarity(anchors(reference), anchors(xy))
        if not lo <= s <= hi:
            raise KeypointError(f"keypoint distances are {s:.2f} x the template's (allowed {lo}-{hi})")
        local = ((xy - t) @ rot) / s
        crossed = [(names[i], names[j]) for i, j in pairs if local[i, 0] >= local[j, 0]]
        if crossed and len(crossed) == len(pairs):
            raise KeypointError("left and right keypoints are swapped (every left_ keypoint is on the "
                                "garment's right)")
        if crossed:
            raise KeypointError(" and ".join(crossed[0]) + " cross (left is not left of right)")
    rot, s, t = _similarity(reference, xy)
    res = np.linalg.norm(reference @ rot.T * s + t - xy, axis=1) / (s * size)
    if not lo <= s <= hi:
        raise KeypointError(f"keypoint distances are {s:.2f} x the template's (allowed {lo}-{hi})")
    worst = int(np.argmax(res))
    if res[worst] > limits.max_residual:
        raise KeypointError(f"{names[worst]} is {res[worst] * s * size * 100:.0f} cm from where the template "
                            f"puts it given the other keypoints (allowed {limits.max_residual * s * size * 100:.0f} cm)")
    return {"residual": float(res[worst]), "scale": s}


# ====================================================================== learned: crops
def crop_box(mask: NDArray[np.bool_], margin: float = 1.3) -> tuple[int, int, int]:
    """The square (x0, y0, side) in pixels centred on the cloth's bounding box, ``margin``
    times its longer side (it may reach past the image; :func:`crop` pads)."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        raise KeypointError("the cloth mask is empty: no garment in view")
    side = max(int(math.ceil(margin * (max(rows.max() - rows.min(), cols.max() - cols.min()) + 1))), 8)
    cx, cy = (cols.min() + cols.max() + 1) / 2, (rows.min() + rows.max() + 1) / 2
    return int(round(cx - side / 2)), int(round(cy - side / 2)), side


def crop(rgb: NDArray[np.uint8], box: tuple[int, int, int], resolution: int) -> NDArray[np.uint8]:
    """The box of ``rgb`` resized to ``resolution`` square (area-averaged), edges replicated."""
    x0, y0, side = box
    h, w = rgb.shape[:2]
    top, left = max(0, -y0), max(0, -x0)
    bottom, right = max(0, y0 + side - h), max(0, x0 + side - w)
    img = cv2.copyMakeBorder(rgb, top, bottom, left, right, cv2.BORDER_REPLICATE) if top or bottom or left or right else rgb
    patch = img[y0 + top:y0 + top + side, x0 + left:x0 + left + side]
    return cv2.resize(patch, (resolution, resolution), interpolation=cv2.INTER_AREA)


def to_crop(uv: NDArray[np.float64], box: tuple[int, int, int], resolution: int) -> NDArray[np.float64]:
    """Image pixels -> crop pixels (OpenCV's resize maps pixel centres this way)."""
    x0, y0, side = box
    return (np.asarray(uv, np.float64) - np.array([x0, y0]) + 0.5) * (resolution / side) - 0.5


def from_crop(uv: NDArray[np.float64], box: tuple[int, int, int], resolution: int) -> NDArray[np.float64]:
    """Crop pixels -> image pixels (inverse of :func:`to_crop`)."""
    x0, y0, side = box
    return (np.asarray(uv, np.float64) + 0.5) * (side / resolution) - 0.5 + np.array([x0, y0])


# ==================================================================== learned: network
ARCH = "deeplabv3_mobilenet_v3_large"
CHECKPOINT_FORMAT = "funnels-keypoints"
CHECKPOINT_VERSION = 1
_MEAN, _STD = 0.5, 0.25  # input scaling: pixels/255 -> roughly zero mean, unit spread


def build_network(n_keypoints: int, head_channels: int = 64) -> Any:
    """torchvision's DeepLabv3 with a MobileNetV3-Large backbone and ``n_keypoints``
    heatmap channels, randomly initialised (``weights=None, weights_backbone=None``:
    nothing is downloaded). The ASPP head is rebuilt with ``head_channels`` instead of
    256, which takes the model from 11 M to 4.8 M parameters (a < 10 MB checkpoint in
    half precision) at no measured cost for six heatmaps."""
    import torch.nn as nn
    from torchvision.models.segmentation import deeplabv3_mobilenet_v3_large
    from torchvision.models.segmentation.deeplabv3 import ASPP

    net = deeplabv3_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=n_keypoints,
                                       aux_loss=False)
    net.classifier = nn.Sequential(
        ASPP(960, [12, 24, 36], head_channels),
        nn.Conv2d(head_channels, head_channels, 3, padding=1, bias=False),
        nn.BatchNorm2d(head_channels),
        nn.ReLU(),
        nn.Conv2d(head_channels, n_keypoints, 1),
    )
    # MobileNetV3's BatchNorm momentum is 0.01 (for ImageNet's million images): after a
    # few hundred steps its running statistics are still far off, and the evaluation-mode
    # network with them (measured: 46 px error where training mode had 6).
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = 0.1
    return net


def _to_tensor(images: NDArray[np.uint8]) -> Any:
    import torch

    x = torch.from_numpy(np.ascontiguousarray(images)).float().permute(0, 3, 1, 2)
    return (x / 255.0 - _MEAN) / _STD


def soft_argmax(logits: Any, window: int = 12) -> tuple[Any, Any]:
    """Keypoints (B, K, 2) as (col, row) and confidences (B, K) from heatmap logits
    (B, K, H, W), differentiably.

    Each channel is a spatial softmax; the keypoint is its expectation over the
    ``(2 window + 1)^2`` pixels around the peak (integral regression, Sun et al. 2018,
    restricted to the peak's neighbourhood so a second mode elsewhere cannot pull it), the
    confidence the probability mass there. DeepLabv3's logits are bilinearly upsampled
    from a 1/16 grid, so their argmax can only sit on that grid; the expectation is
    continuous, which is what makes sub-pixel keypoints possible.
    """
    import torch

    b, k, h, w = logits.shape
    prob = torch.softmax(logits.reshape(b, k, h * w).float(), dim=-1).reshape(b, k, h, w)
    with torch.no_grad():
        peak = prob.reshape(b, k, -1).argmax(-1)
        pr, pc = (peak // w).float(), (peak % w).float()
    rows = torch.arange(h, dtype=torch.float32).view(1, 1, h, 1)
    cols = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w)
    near = ((rows - pr[..., None, None]).abs() <= window) & ((cols - pc[..., None, None]).abs() <= window)
    local = prob * near
    mass = local.sum((-1, -2))
    u = (local * cols).sum((-1, -2)) / mass.clamp_min(1e-12)
    v = (local * rows).sum((-1, -2)) / mass.clamp_min(1e-12)
    return torch.stack([u, v], dim=-1), mass


def decode_heatmaps(logits: Any, window: int = 12) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`soft_argmax` as numpy: keypoints (B, K, 2) and confidences (B, K)."""
    import torch

    with torch.no_grad():
        uv, conf = soft_argmax(logits, window)
    return uv.double().numpy(), conf.double().numpy()


class CheckpointError(ValueError):
    """A keypoint checkpoint that cannot be used; the message names the file and the field."""


class KeypointModel:
    """A trained keypoint detector: the network plus what it was trained for.

    Attributes:
        category: garment category.
        names: keypoint names, one heatmap channel each, in this order.
        resolution: the network's square input size (pixels).
        crop_margin: the crop around the cloth mask, times the cloth's longer side.
        report: the training report stored with the checkpoint.
    """

    def __init__(self, network: Any, *, category: str, names: Sequence[str], resolution: int = 128,
                 crop_margin: float = 1.3, head_channels: int = 64, report: dict[str, Any] | None = None,
                 path: str | None = None) -> None:
        self.network = network.eval()
        self.category = category
        self.names = tuple(names)
        self.resolution = int(resolution)
        self.crop_margin = float(crop_margin)
        self.head_channels = int(head_channels)
        self.report = dict(report or {})
        self.path = path

    # ------------------------------------------------------------------ inference
    def predict(self, rgb: NDArray[np.uint8], mask: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Keypoints of the garment in ``rgb`` (cloth ``mask``): pixels (K, 2) as (col,
        row) in ``rgb`` and confidences (K,) in [0, 1]."""
        import torch

        box = crop_box(mask, self.crop_margin)
        patch = crop(np.asarray(rgb, np.uint8), box, self.resolution)
        with torch.no_grad():
            logits = self.network(_to_tensor(patch[None]))["out"]
        uv, conf = decode_heatmaps(logits)
        return from_crop(uv[0], box, self.resolution), conf[0]

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the checkpoint (weights in half precision: half the size, same answers
        to within a hundredth of a pixel)."""
        import torch

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in self.network.state_dict().items()}
        torch.save({
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "arch": ARCH,
            "category": self.category, "names": list(self.names), "resolution": self.resolution,
            "crop_margin": self.crop_margin, "head_channels": self.head_channels,
            "report": json.loads(json.dumps(self.report)), "state_dict": state,
        }, path)
        return path

    @classmethod
    def load(cls, path: str | Path, *, category: str | None = None) -> KeypointModel:
        """Read a checkpoint written by :meth:`save`, checking what it was trained for.

        Args:
            path: the ``.pt`` file.
            category: the category the caller needs (None: any).

        Raises:
            CheckpointError: unreadable file, or a field that does not match (the message
                names the file and the field).
        """
        import torch

        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"{path}: no such keypoint checkpoint")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a damaged file
            raise CheckpointError(f"{path}: not a readable keypoint checkpoint ({type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''})") from None

        def field(name: str, kind: type | tuple[type, ...]) -> Any:
            if not isinstance(ckpt, dict) or name not in ckpt:
                raise CheckpointError(f"{path}: field '{name}' is missing")
            if not isinstance(ckpt[name], kind):
                raise CheckpointError(f"{path}: field '{name}' is a {type(ckpt[name]).__name__}")
            return ckpt[name]

        if field("format", str) != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path}: field 'format' is {ckpt['format']!r}, not {CHECKPOINT_FORMAT!r}")
        if field("version", int) != CHECKPOINT_VERSION:
            raise CheckpointError(f"{path}: field 'version' is {ckpt['version']}, this code reads "
                                  f"{CHECKPOINT_VERSION}")
        if field("arch", str) != ARCH:
            raise CheckpointError(f"{path}: field 'arch' is {ckpt['arch']!r}, not {ARCH!r}")
        cat = field("category", str)
        if cat not in KEYPOINT_NAMES:
            raise CheckpointError(f"{path}: field 'category' is {cat!r}, not a known category")
        if category is not None and cat != category:
            raise CheckpointError(f"{path}: field 'category' is {cat!r}, but {category!r} keypoints are needed")
        names = tuple(field("names", list))
        if names != KEYPOINT_NAMES[cat]:
            raise CheckpointError(f"{path}: field 'names' is {list(names)}, expected {list(KEYPOINT_NAMES[cat])} "
                                  f"for {cat}")
        res = field("resolution", int)
        if res < 32 or res % 16:
            raise CheckpointError(f"{path}: field 'resolution' is {res}; must be a multiple of 16, >= 32")
        head = field("head_channels", int)
        margin = float(field("crop_margin", (int, float)))
        net = build_network(len(names), head)
        state = field("state_dict", dict)
        try:
            net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
        except (RuntimeError, AttributeError) as exc:
            raise CheckpointError(f"{path}: field 'state_dict' does not fit the network "
                                  f"({str(exc).splitlines()[0][:200]})") from None
        return cls(net, category=cat, names=names, resolution=res, crop_margin=margin, head_channels=head,
                   report=ckpt.get("report") if isinstance(ckpt.get("report"), dict) else {}, path=str(path))


# ==================================================================== learned: dataset
DATASET_VERSION = 1


@dataclass
class KeypointDataset:
    """Simulated cloth configurations with keypoint vertices, re-rendered at will.

    Configurations are stored as vertices, not images, so training can render each one
    at a new pose every epoch (rotation, translation, mirror) for free.

    Attributes:
        category / names: what the keypoints are.
        vertices / triangles / face_layer: per configuration, the cloth mesh.
        keypoint_ids: (N, K) the keypoint vertex of each name.
        instance / split / kind / coverage: per configuration, the garment instance, its
            split (``"train"``/``"test"``: the simulator's fixed instance split), how it
            was made (``"canonical"``/``"easy"``) and its coverage of the canonical mask.
        meta: generation settings.
    """

    category: str
    names: tuple[str, ...]
    vertices: list[NDArray[np.float32]] = field(default_factory=list)
    triangles: list[NDArray[np.int32]] = field(default_factory=list)
    face_layer: list[NDArray[np.int8]] = field(default_factory=list)
    keypoint_ids: list[list[int]] = field(default_factory=list)
    instance: list[int] = field(default_factory=list)
    split: list[str] = field(default_factory=list)
    kind: list[str] = field(default_factory=list)
    coverage: list[float] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.vertices)

    def indices(self, split: str) -> list[int]:
        return [i for i, s in enumerate(self.split) if s == split]

    def save(self, path: str | Path) -> Path:
        """Write the dataset to an ``.npz`` (ragged meshes concatenated with offsets)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        nv = np.cumsum([0] + [len(v) for v in self.vertices])
        nt = np.cumsum([0] + [len(t) for t in self.triangles])
        meta = dict(self.meta, version=DATASET_VERSION, category=self.category, names=list(self.names),
                    instance=self.instance, split=self.split, kind=self.kind, coverage=self.coverage)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(
            tmp,
            vertices=np.concatenate(self.vertices).astype(np.float32) if self.vertices else np.zeros((0, 3), np.float32),
            triangles=np.concatenate(self.triangles).astype(np.int32) if self.triangles else np.zeros((0, 3), np.int32),
            face_layer=np.concatenate(self.face_layer).astype(np.int8) if self.face_layer else np.zeros(0, np.int8),
            v_offset=nv, t_offset=nt, keypoint_ids=np.asarray(self.keypoint_ids, np.int32).reshape(len(self), -1),
            meta=np.array(json.dumps(meta)),
        )
        tmp.replace(path)  # atomic: an interrupted save never leaves half a cache
        return path

    @classmethod
    def load(cls, path: str | Path) -> KeypointDataset:
        with np.load(Path(path), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("version") != DATASET_VERSION:
                raise ValueError(f"{path}: dataset version {meta.get('version')}, expected {DATASET_VERSION}")
            nv, nt = z["v_offset"], z["t_offset"]
            ds = cls(meta.pop("category"), tuple(meta.pop("names")))
            ds.vertices = [z["vertices"][nv[i]:nv[i + 1]] for i in range(len(nv) - 1)]
            ds.triangles = [z["triangles"][nt[i]:nt[i + 1]] for i in range(len(nt) - 1)]
            ds.face_layer = [z["face_layer"][nt[i]:nt[i + 1]] for i in range(len(nt) - 1)]
            ds.keypoint_ids = z["keypoint_ids"].tolist()
        for key in ("instance", "split", "kind", "coverage"):
            setattr(ds, key, list(meta.pop(key)))
        meta.pop("version")
        ds.meta = meta
        return ds


def generate_dataset(
    category: str,
    n_samples: int,
    *,
    seed: int = 0,
    cache: str | Path | None = None,
    test_fraction: float = 0.2,
    easy_fraction: float = 0.5,
    min_coverage: float = 0.6,
    max_new: int | None = None,
    progress: bool = True,
) -> KeypointDataset:
    """Simulate ``n_samples`` configurations (one per garment instance), or finish a cache.

    Configurations alternate between the settled canonical garment and the paper's easy
    task (canonical, then one point dragged 0.5-1 m), keeping those whose mask covers
    at least ``min_coverage`` of the canonical mask (the paper: 60 %); a rejected draw
    is retried with the next task seed, up to three times per instance. The
    ``test_fraction`` (80/20) of configurations come from the simulator's test
    instances, which training never sees. Runs the physics simulation: wrap the command
    in ``flock /tmp/funnels-sim.lock``.

    Args:
        category: garment category.
        n_samples: configurations wanted in all.
        seed: picks the instances and the tasks.
        cache: an ``.npz`` to resume from and save to (after every configuration).
        test_fraction: share of configurations from test instances.
        easy_fraction: share of easy-task (dragged) configurations.
        min_coverage: the coverage filter.
        max_new: simulate at most this many new configurations in this call (to share
            the simulator lock in chunks); the cache is then incomplete.
        progress: draw a progress line on stderr.
    """
    from funnels.robots.sim.camera import CameraConfig, make_camera, render
    from funnels.robots.sim.garments import seeds_for_split
    from funnels.robots.sim.tasks import GenerationConfig, make_task
    from funnels.robots.sim.world import SimWorld

    names = names_for(category)
    settings = dict(n_samples=n_samples, seed=seed, test_fraction=test_fraction, easy_fraction=easy_fraction,
                    min_coverage=min_coverage, generation=GenerationConfig().__dict__)
    ds = KeypointDataset(category, names, meta=settings)
    if cache is not None and Path(cache).is_file():
        ds = KeypointDataset.load(cache)
        if ds.category != category or ds.meta.get("n_samples") != n_samples or ds.meta.get("seed") != seed:
            raise ValueError(f"{cache}: cached for {ds.category}, {ds.meta.get('n_samples')} samples, seed "
                             f"{ds.meta.get('seed')}; remove it or pass the same settings")
    n_test = int(round(n_samples * test_fraction))
    plan = [("train", i) for i in range(n_samples - n_test)] + [("test", i) for i in range(n_test)]
    # Slot k of a split takes instance k of its pool, or instance n + k when that one
    # cannot be built (the spares never overlap another slot's first choice).
    pools = {s: seeds_for_split(category, s, 2 * n_samples, start=seed * 10_000) for s in ("train", "test")}
    done = set(zip(ds.split, ds.meta.get("slots", [])))
    todo = [slot for slot in plan if slot not in done]
    if max_new is not None:
        todo = todo[:max_new]
    if not todo:
        return ds
    camera = make_camera(CameraConfig(), 480)
    world = None
    bar = None
    if progress:
        from funnels.behaviours.progress import progress_bar

        bar = progress_bar(len(plan), f"simulating {category} configurations", "configuration", initial=len(done))
    try:
        for split, k in todo:
            # A fresh world per configuration: one reused over several tasks once hung in a
            # step for minutes (the same task alone in a new world took 7 s).
            if world is not None:
                world.close()
            world = SimWorld()
            # Bresenham's rule spreads the easy configurations evenly over the slots.
            kind = "easy" if int((k + 1) * easy_fraction) > int(k * easy_fraction) else "canonical"
            found = None
            for inst in (pools[split][k], pools[split][n_samples + k]):
                try:
                    for attempt in range(3):
                        task = make_task(category, kind, inst, seed * 100_003 + k * 7 + attempt, world=world)
                        garment = task.garment()
                        area = render(camera, task.goal_canonical, garment.triangles, garment.face_layer)[2].sum()
                        cov = float(render(camera, task.vertices, garment.triangles, garment.face_layer)[2].sum()
                                    / area)
                        if cov >= min_coverage:
                            found = (inst, task, garment, cov)
                            break
                except (KeyError, ValueError, RuntimeError) as exc:  # an instance the simulator cannot build
                    print(f"skipping {category} instance {inst}: {type(exc).__name__}: {exc}", file=sys.stderr)
                if found:
                    break
            if found is None:
                raise RuntimeError(f"slot {split} {k}: no {kind} configuration of {category} reached coverage "
                                   f"{min_coverage}")
            inst, task, garment, cov = found
            ds.vertices.append(task.vertices.astype(np.float32))
            ds.triangles.append(garment.triangles.astype(np.int32))
            ds.face_layer.append(garment.face_layer.astype(np.int8))
            ds.keypoint_ids.append([int(garment.keypoints[n]) for n in names])
            ds.instance.append(int(inst))
            ds.split.append(split)
            ds.kind.append(kind)
            ds.coverage.append(cov)
            ds.meta.setdefault("slots", []).append(k)
            if cache is not None:
                ds.save(cache)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{split} instance {inst} {kind} coverage {cov:.2f}")
    finally:
        if world is not None:
            world.close()
        if bar is not None:
            bar.close()
    return ds


@dataclass(frozen=True)
class Augment:
    """How each training render is posed and cropped.

    Attributes:
        rotation: headings drawn uniformly in +-this (radians; pi: any heading).
        translation: centre drawn uniformly in +-this (m) in x and y.
        mirror: probability of mirroring the garment (left and right names exchanged).
        margin: crop margins drawn uniformly in this range.
        jitter: crop centre shifted by up to this fraction of its side.
        turn_over: probability of turning the garment over, back side up, its sides named
            as seen (as the truth detector names them): the funnel counts a shirt lying
            back up as canonical, and a detector that saw only fronts misses it.
        recolour: probability of permuting the colour channels and scaling the
            brightness by 0.7-1.3, so the network learns shapes, not one shirt's colour.
    """

    rotation: float = math.pi
    translation: float = 0.12
    mirror: float = 0.5
    margin: tuple[float, float] = (1.15, 1.45)
    jitter: float = 0.06
    turn_over: float = 0.0
    recolour: float = 0.0


def render_sample(
    ds: KeypointDataset,
    i: int,
    rng: np.random.Generator | None,
    *,
    camera: CameraModel,
    resolution: int,
    augment: Augment = Augment(),
    margin: float = 1.3,
) -> tuple[NDArray[np.uint8], NDArray[np.float64], tuple[int, int, int], NDArray[np.float64]]:
    """Render configuration ``i`` at a random pose (``rng`` None: as stored) and crop it.

    Returns the crop (R, R, 3), the keypoints in it (K, 2), the crop box, and the
    keypoints in the full image (K, 2).
    """
    from funnels.robots.sim.camera import render
    from funnels.robots.sim.reference import flipped_over

    v = ds.vertices[i].astype(np.float64).copy()
    ids = list(ds.keypoint_ids[i])
    box_margin, shift = margin, np.zeros(2)
    if rng is not None:
        centre = v[:, :2].mean(0)
        v[:, :2] -= centre
        if rng.random() < augment.mirror:
            v[:, 0] *= -1.0
            ids = _sides_swapped(ids, ds.names)
        if augment.turn_over and rng.random() < augment.turn_over:
            # About the garment's axis (the back layer on top): seen from above the sides
            # change places.
            v = flipped_over(v)
            ids = _sides_swapped(ids, ds.names)
        theta = rng.uniform(-augment.rotation, augment.rotation)
        c, s = math.cos(theta), math.sin(theta)
        v[:, :2] = v[:, :2] @ np.array([[c, s], [-s, c]]) + rng.uniform(-augment.translation, augment.translation, 2)
        box_margin = rng.uniform(*augment.margin)
        shift = rng.uniform(-augment.jitter, augment.jitter, 2)
    rgb, _, mask = render(camera, v, ds.triangles[i], ds.face_layer[i])
    if rng is not None and augment.recolour and rng.random() < augment.recolour:
        cloth = rgb[mask][:, rng.permutation(3)].astype(np.float64) * rng.uniform(0.7, 1.3)
        rgb[mask] = np.clip(cloth, 0, 255).astype(np.uint8)
    x0, y0, side = crop_box(mask, box_margin)
    box = (int(round(x0 + shift[0] * side)), int(round(y0 + shift[1] * side)), side)
    uv = camera.table_to_pixel(v[ids])
    return crop(rgb, box, resolution), to_crop(uv, box, resolution), box, uv


def _sides_swapped(ids: Sequence[int], names: Sequence[str]) -> list[int]:
    """Keypoint vertex ids (in ``names`` order) with every left/right pair exchanged."""
    index = {n: k for k, n in enumerate(names)}
    return [ids[index[mirror_name(n)]] for n in names]


def _targets(uv: NDArray[np.float64], resolution: int, sigma: float) -> NDArray[np.float32]:
    """Gaussian heatmaps (K, R, R), each normalised to sum 1 (a spatial distribution)."""
    g = np.arange(resolution, dtype=np.float64)
    out = np.zeros((len(uv), resolution, resolution), np.float32)
    for k, (u, v) in enumerate(uv):
        hx = np.exp(-0.5 * ((g - u) / sigma) ** 2)
        hy = np.exp(-0.5 * ((g - v) / sigma) ** 2)
        m = np.outer(hy, hx)
        out[k] = m / max(float(m.sum()), 1e-12)
    return out


def evaluate(model: KeypointModel, ds: KeypointDataset, indices: Sequence[int], *, views: int = 4,
             seed: int = 1, augment: Augment = Augment()) -> dict[str, Any]:
    """Mean pixel error of ``model`` on configurations ``indices``, each rendered at
    ``views`` seeded random poses; errors in pixels of the full camera image at 128 px
    (the paper's unit), of the network's crop, and in centimetres on the table."""
    import torch

    from funnels.robots.sim.camera import CameraConfig, make_camera, pixel_size

    camera = make_camera(CameraConfig(), 480)
    rng = np.random.default_rng(seed)
    full, crop_err, per = [], [], {n: [] for n in model.names}
    model.network.eval()
    for i in indices:
        for _ in range(views):
            img, uv_crop, box, uv = render_sample(ds, i, rng, camera=camera, resolution=model.resolution,
                                                  augment=augment, margin=model.crop_margin)
            with torch.no_grad():
                pred, _ = decode_heatmaps(model.network(_to_tensor(img[None]))["out"])
            e_crop = np.linalg.norm(pred[0] - uv_crop, axis=1)
            e_full = np.linalg.norm(from_crop(pred[0], box, model.resolution) - uv, axis=1)
            crop_err.extend(e_crop)
            full.extend(e_full * 128.0 / camera.width)
            for n, e in zip(model.names, e_full):
                per[n].append(e * 128.0 / camera.width)
    full_a = np.asarray(full)
    px_m = pixel_size(camera) * camera.width / 128.0
    return {
        "mean_px128": float(full_a.mean()), "median_px128": float(np.median(full_a)),
        "p90_px128": float(np.percentile(full_a, 90)), "max_px128": float(full_a.max()),
        "mean_px_crop": float(np.mean(crop_err)), "mean_cm": float(full_a.mean() * px_m * 100),
        "per_keypoint_px128": {n: float(np.mean(v)) for n, v in per.items()},
        "images": int(len(full_a) // max(len(model.names), 1)),
    }


def train_keypoints(
    category: str,
    out: str | Path,
    n_samples: int = 200,
    epochs: int = 40,
    seed: int = 0,
    *,
    cache: str | Path | None = None,
    repeats: int = 4,
    batch_size: int = 16,
    lr: float = 1e-3,
    resolution: int = 128,
    sigma: float = 2.0,
    integral_weight: float = 0.2,
    head_channels: int = 64,
    augment: Augment = Augment(),
    test_views: int = 4,
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train a keypoint detector for ``category`` on simulated configurations and save it.

    The dataset (:func:`generate_dataset`: ``n_samples`` configurations with coverage
    >= 60 %, 80/20 train/test by garment instance) is read from ``cache`` when it is
    complete there, else simulated (then wrap the command in ``flock
    /tmp/funnels-sim.lock``). Each epoch renders every training configuration
    ``repeats`` times at random poses (:class:`Augment`). The loss is the cross-entropy
    of each keypoint's spatial softmax against a Gaussian of ``sigma`` pixels, plus
    ``integral_weight`` times the smooth-L1 pixel error of its :func:`soft_argmax` (the
    cross-entropy alone leaves the keypoint on the logits' 16 px grid: 6 px error where
    both reach 2 px on the same images). Adam with a one-cycle learning-rate schedule.

    Args:
        category: garment category.
        out: the checkpoint to write (``.pt``).
        n_samples: configurations in the dataset (train + test).
        epochs: passes over the training configurations.
        seed: seeds the dataset, the initialisation and the augmentation.
        cache: the dataset ``.npz`` (default: ``/tmp/funnels-keypoints-{category}-{n}-{seed}.npz``).
        repeats: renders of each training configuration per epoch.
        batch_size / lr: optimiser settings.
        resolution: network input size (pixels).
        sigma: heatmap target spread (pixels of the crop).
        integral_weight: weight of the soft-argmax pixel loss.
        head_channels: ASPP width (:func:`build_network`).
        augment: pose and crop randomisation.
        test_views: renders of each test configuration for the reported error.
        threads: torch CPU threads (None: torch's default).
        progress: draw a progress line on stderr.

    Returns:
        The report (also stored in the checkpoint): dataset sizes, settings, the test
        split's pixel errors (:func:`evaluate`), training time, checkpoint size.
    """
    import torch

    from funnels.robots.sim.camera import CameraConfig, make_camera

    t0 = time.monotonic()
    if threads:
        torch.set_num_threads(threads)
    cache = Path(cache) if cache else Path(f"/tmp/funnels-keypoints-{category}-{n_samples}-{seed}.npz")
    ds = generate_dataset(category, n_samples, seed=seed, cache=cache, progress=progress)
    train_idx, test_idx = ds.indices("train"), ds.indices("test")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    camera = make_camera(CameraConfig(), 480)
    net = build_network(len(ds.names), head_channels)
    model = KeypointModel(net, category=category, names=ds.names, resolution=resolution, head_channels=head_channels)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=1e-5)
    steps_per_epoch = math.ceil(len(train_idx) * repeats / batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(epochs * steps_per_epoch, 1),
                                                pct_start=0.1)
    bar = None
    if progress:
        from funnels.behaviours.progress import progress_bar

        bar = progress_bar(epochs, f"training {category} keypoints", "epoch")
    history = []
    for epoch in range(epochs):
        net.train()
        order = rng.permutation(np.repeat(train_idx, repeats))
        losses = []
        for b0 in range(0, len(order), batch_size):
            batch = order[b0:b0 + batch_size]
            if len(batch) < 2:  # BatchNorm needs two samples
                continue
            imgs, tgts, labels = [], [], []
            for i in batch:
                img, uv, _, _ = render_sample(ds, int(i), rng, camera=camera, resolution=resolution, augment=augment,
                                              margin=model.crop_margin)
                imgs.append(img)
                tgts.append(_targets(uv, resolution, sigma))
                labels.append(uv)
            logits = net(_to_tensor(np.stack(imgs)))["out"]
            target = torch.from_numpy(np.stack(tgts)).flatten(2)
            ce = -(target * torch.log_softmax(logits.flatten(2), dim=-1)).sum(-1).mean()
            uv_pred, _ = soft_argmax(logits)
            loss = ce + integral_weight * torch.nn.functional.smooth_l1_loss(uv_pred, torch.from_numpy(
                np.stack(labels)).float())
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
        history.append(float(np.mean(losses)) if losses else float("nan"))
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"loss {history[-1]:.3f}")
    if bar is not None:
        bar.close()
    test = evaluate(model, ds, test_idx, views=test_views, seed=seed + 1, augment=augment)
    model.report = {
        "category": category, "n_samples": len(ds), "n_train": len(train_idx), "n_test": len(test_idx),
        "easy": int(sum(k == "easy" for k in ds.kind)), "min_coverage": ds.meta.get("min_coverage"),
        "mean_coverage": float(np.mean(ds.coverage)), "epochs": epochs, "seed": seed, "repeats": repeats,
        "batch_size": batch_size, "lr": lr, "resolution": resolution, "sigma": sigma,
        "integral_weight": integral_weight,
        "head_channels": head_channels, "augment": {k: v for k, v in augment.__dict__.items()},
        "loss_history": history, "test": test, "train_time_s": time.monotonic() - t0,
        "test_instances": sorted({ds.instance[i] for i in test_idx}),
    }
    path = model.save(out)
    model.report["checkpoint"] = str(path)
    model.report["size_mb"] = path.stat().st_size / 1e6
    return model.report
