"""Vertex-based rewards of Cloth Funnels (simulation only): R_unf, R_C, R_A and R_CA.

``v`` are the current cloth vertices, ``g`` the canonical garment's vertices placed at
the goal pose (same indexing). Everything is planar: heights (column 2, z up from the
table, when present) are dropped, as in the public implementation.

- ``R_unf = mean_i ||g_i - v_i||``: plain per-vertex distance (the unfactorised reward).
- ``T``: the best rigid planar (x, y, yaw) fit of ``g`` onto ``v``, refitted on inliers
  ``||T(g)_i - v_i|| <= tau * scale`` so that a folded-in sleeve does not drag it
  (:func:`best_alignment`). ``g' = T(g)``.
- ``R_C = mean ||v - g'||``: the shape mismatch left once the pose is factored out.
- ``R_A = mean ||g' - g||``: how far the best-fitting pose is from the goal pose.
- ``R_CA = (1 - alpha) R_C + alpha R_A``.

All four are divided by ``scale = sqrt(h * w)`` of the canonical garment's bounding box,
and so is ``tau``, which makes them comparable across garment sizes.

Sign convention: this module returns the *distances* (non-negative, lower is better), as
the paper's result tables do; the paper's rewards are their negatives, and
:func:`delta_rewards` turns two of them into the training target (positive = better).

Variant. The defaults follow the paper: ``alpha = 0.6`` (weight on R_A), ``tau = 0.3``,
one best-alignment shared by R_C and R_A, outliers filtered with ``<=``. The public
implementation (real-stanford/cloth-funnels) weights 0.65 deformable / 0.35 rigid, i.e.
``alpha = 0.35`` in the formula above (:data:`IMPLEMENTATION_ALPHA`), keeps
``tau = 0.3`` but of ``sqrt`` of the canonical cloth *area* rather than of its bounding
box, and fits the two directions separately (current onto goal for R_C, goal onto
current for R_A). Both ``alpha`` and ``tau`` are parameters.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

PAPER_ALPHA = 0.6
"""Weight of R_A in R_CA reported best in the paper."""
PAPER_TAU = 0.3
"""Inlier threshold, in units of ``scale``, reported best in the paper."""
IMPLEMENTATION_ALPHA = 0.35
"""The public implementation's R_A weight (its ``1 - deformable_weight``, 1 - 0.65)."""
IMPLEMENTATION_TAU = 0.3
"""The public implementation's ``THRESHOLD_COEFF`` (times sqrt of the cloth area)."""
DELTA_REWARD_SCALE = 0.072
"""Divisor of delta rewards in the public implementation (``DELTA_WEIGHTED_REWARDS_STD``)."""
MIN_INLIERS = 3
"""Fewest inliers a refit may use; below it the previous fit is kept."""


# ----------------------------------------------------------------------------- types
@dataclass(frozen=True)
class PlanarTransform:
    """A rigid planar motion ``p -> R(yaw) p + translation`` in the table frame.

    Attributes:
        yaw: Rotation about z, radians, counter-clockwise, in (-pi, pi].
        translation: (tx, ty) in the same unit as the vertices (metres).
    """

    yaw: float
    translation: tuple[float, float]

    @classmethod
    def identity(cls) -> PlanarTransform:
        """The transform that moves nothing."""
        return cls(0.0, (0.0, 0.0))

    @property
    def rotation(self) -> NDArray[np.float64]:
        """The 2x2 rotation matrix ``R(yaw)``."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s], [s, c]])

    def apply(self, points: ArrayLike) -> NDArray[np.float64]:
        """Moves ``points`` of shape (N, 2) or (N, 3); a z column is kept as it is.

        Args:
            points: Positions, x and y first.

        Returns:
            A new float array of the same shape.
        """
        p = np.array(points, dtype=np.float64)
        p[:, :2] = p[:, :2] @ self.rotation.T + np.asarray(self.translation)
        return p


@dataclass(frozen=True, eq=False)
class Alignment:
    """Result of :func:`best_alignment`.

    Attributes:
        transform: ``T``, mapping the goal onto the current vertices.
        aligned: ``g' = T(g)``, shape (N, 2) (heights dropped).
        inliers: Boolean (N,): the vertices the final ``T`` was fitted on.
        refits: Filtered refits done after the fit on all points (<= ``iterations``).
    """

    transform: PlanarTransform
    aligned: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    refits: int


@dataclass(frozen=True)
class Rewards:
    """Normalised reward distances of one state (non-negative, lower is better).

    The paper's rewards are the negatives of these.

    Attributes:
        r_unf: ``mean ||g - v|| / scale``.
        r_c: ``mean ||v - g'|| / scale`` (canonicalisation: shape only).
        r_a: ``mean ||g' - g|| / scale`` (alignment: pose only).
        r_ca: ``(1 - alpha) r_c + alpha r_a``.
        alpha: The weight used for ``r_ca``.
        transform: Best alignment ``T`` (goal, or its mirror, onto the current state).
        mirrored: True when the goal's left-right mirror scored better and was used.
        inlier_fraction: Share of vertices ``T`` was fitted on.
        scale: The normaliser ``sqrt(h * w)``, in the vertices' unit.
    """

    r_unf: float
    r_c: float
    r_a: float
    r_ca: float
    alpha: float
    transform: PlanarTransform
    mirrored: bool
    inlier_fraction: float
    scale: float


@dataclass(frozen=True)
class DeltaRewards:
    """Training targets: ``(before - after) / scale`` per term; positive = improved."""

    unf: float
    c: float
    a: float
    ca: float


# ----------------------------------------------------------------------------- inputs
def _planar(points: ArrayLike, name: str) -> NDArray[np.float64]:
    """The (N, 2) float xy columns of an (N, 2) or (N, 3) array, validated."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3), got {p.shape}")
    if p.shape[0] < MIN_INLIERS:
        raise ValueError(f"{name} needs at least {MIN_INLIERS} vertices, got {p.shape[0]}")
    if not np.isfinite(p[:, :2]).all():
        raise ValueError(f"{name} holds NaN or infinite coordinates")
    return p[:, :2]


def _pair(goal: ArrayLike, verts: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    g, v = _planar(goal, "goal"), _planar(verts, "verts")
    if g.shape[0] != v.shape[0]:
        raise ValueError(
            f"goal and verts must index the same vertices: {g.shape[0]} != {v.shape[0]}"
        )
    return g, v


def canonical_scale(canonical_vertices: ArrayLike) -> float:
    """``sqrt(h * w)`` of the xy bounding box of the canonical (flat, unrotated) garment.

    Args:
        canonical_vertices: (N, 2) or (N, 3) vertices in the garment's canonical frame.

    Returns:
        The normaliser, in the vertices' unit.

    Raises:
        ValueError: If the bounding box is degenerate.
    """
    c = _planar(canonical_vertices, "canonical_vertices")
    w, h = np.ptp(c, axis=0)
    return _scale_from_size((float(h), float(w)))


def _scale_from_size(size: tuple[float, float]) -> float:
    h, w = (float(x) for x in size)
    if not (h > 0 and w > 0 and math.isfinite(h * w)):
        raise ValueError(f"canonical garment size (h, w) must be positive, got {size}")
    return math.sqrt(h * w)


def _resolve_scale(canonical: ArrayLike | None, size: tuple[float, float] | None) -> float:
    if (canonical is None) == (size is None):
        raise ValueError(
            "pass exactly one of canonical= (canonical vertices) or size= ((h, w) of the "
            "canonical garment's bounding box): rewards are normalised by sqrt(h * w)"
        )
    return canonical_scale(canonical) if canonical is not None else _scale_from_size(size)


# ----------------------------------------------------------------------------- mirror
def mirror_correspondence(canonical_vertices: ArrayLike, *, chunk: int = 1024) -> NDArray[np.intp]:
    """Vertex ``i`` of a left-right mirrored garment sits where vertex ``m[i]`` sits.

    Mirrors the canonical vertices about the vertical line through the middle of their
    bounding box (x -> -x in a centred canonical frame) and takes, for each, the nearest
    canonical vertex (all given columns, so a front layer maps to the front layer).
    Exact brute force in chunks: O(N^2) time, O(chunk * N) memory; under 1 s at 10k
    vertices, so compute it once per garment (``rewards`` caches it).

    Args:
        canonical_vertices: (N, 2) or (N, 3) vertices in the canonical frame.
        chunk: Rows of the distance matrix held at once.

    Returns:
        Integer array ``m`` of shape (N,).
    """
    c = np.asarray(canonical_vertices, dtype=np.float64)
    _planar(c, "canonical_vertices")
    flipped = c.copy()
    flipped[:, 0] = (c[:, 0].min() + c[:, 0].max()) - c[:, 0]
    sq = np.einsum("ij,ij->i", c, c)
    out = np.empty(len(c), dtype=np.intp)
    for start in range(0, len(c), chunk):
        f = flipped[start : start + chunk]
        # |f|^2 is constant per row, so it does not change the argmin.
        out[start : start + chunk] = np.argmin(sq[None, :] - 2.0 * (f @ c.T), axis=1)
    return out


@functools.lru_cache(maxsize=8)
def _cached_mirror_index(data: bytes, shape: tuple[int, ...]) -> NDArray[np.intp]:
    index = mirror_correspondence(np.frombuffer(data, dtype=np.float64).reshape(shape))
    index.flags.writeable = False
    return index


def mirrored_goal(
    goal: ArrayLike,
    *,
    mirror_index: ArrayLike | None = None,
    goal_pose: tuple[float, float, float] | None = None,
) -> NDArray[np.float64]:
    """The goal's left-right mirror (x -> -x in the goal's own frame), planar.

    With ``mirror_index`` the mirror is ``g[mirror_index]``: the goal's own positions
    re-indexed, so its axis is implicit and the point set is exactly the goal's. Without
    it, each vertex is reflected about the goal frame's y axis, the line through
    ``(x, y)`` along direction ``theta + pi/2`` (the canonical symmetry axis is assumed
    at canonical x = 0).

    Args:
        goal: (N, 2) or (N, 3) goal vertices.
        mirror_index: Correspondence from :func:`mirror_correspondence` (or the garment
            generator).
        goal_pose: ``(x, y, theta)`` of the goal: canonical garment rotated by theta
            about z, then moved to (x, y).

    Returns:
        (N, 2) mirrored goal positions.

    Raises:
        ValueError: If neither ``mirror_index`` nor ``goal_pose`` is given, or the index
            does not fit the goal.
    """
    g = _planar(goal, "goal")
    if mirror_index is not None:
        m = np.asarray(mirror_index)
        if m.shape != (len(g),) or not np.issubdtype(m.dtype, np.integer):
            raise ValueError(f"mirror_index must be {len(g)} integers, got {m.dtype} {m.shape}")
        if len(m) and (m.min() < 0 or m.max() >= len(g)):
            raise ValueError("mirror_index holds indices outside the goal's vertices")
        return g[m]
    if goal_pose is None:
        raise ValueError("mirroring needs mirror_index=, canonical= or goal_pose=")
    x, y, theta = (float(p) for p in goal_pose)
    axis = np.array([math.cos(theta), math.sin(theta)])  # goal frame's x axis
    offset = (g - (x, y)) @ axis
    return g - 2.0 * offset[:, None] * axis


def halves_gap(vertices: ArrayLike, mirror_index: ArrayLike, scale: float) -> float:
    """How far the garment's left half lies from its right: the mean table-plane distance
    of each vertex from its mirror partner, over ``scale`` (:func:`canonical_scale`).

    A lengthwise fold (the pants fold: one leg laid on the other) brings it down (the
    simulated pants' reference folds 0.12-0.16: the layers lie offset, not exactly
    mirrored); a flat garment sits near half its width (0.36-0.42), and a fold that draws
    one half *beside* the other instead of onto it stays high however compact it is
    (0.21-0.24), which R_unf against the reference fold does not tell apart
    (docs/results.md, pants).

    Raises:
        ValueError: If ``mirror_index`` does not fit the vertices, or ``scale`` is not positive.
    """
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    v = _planar(vertices, "vertices")
    partners = mirrored_goal(v, mirror_index=mirror_index)
    return float(np.linalg.norm(v - partners, axis=1).mean()) / scale


# ----------------------------------------------------------------------------- fitting
# Rows of the per-vertex term matrix. Weighted sums of the first nine give any Kabsch
# fit, and a linear combination of all ten gives every squared residual, so a refit and
# its residuals are one matrix product each, whatever the inlier set.
_ONE, _GX, _GY, _VX, _VY, _GXVX, _GXVY, _GYVX, _GYVY, _G2V2 = range(10)


def _terms(
    goals: NDArray[np.float64], verts: NDArray[np.float64],
    og: NDArray[np.float64], ov: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Per-vertex terms (B, 10, N) of goals (B, 2, N) about ``og`` (B, 2) against
    ``verts`` (2, N) about ``ov`` (2,).

    Written in place into one array: at a few thousand vertices, allocating temporaries
    costs more than the arithmetic.
    """
    out = np.empty((goals.shape[0], 10, goals.shape[2]))
    gx, gy, vx, vy = out[:, _GX], out[:, _GY], out[:, _VX], out[:, _VY]
    out[:, _ONE] = 1.0
    np.subtract(goals[:, 0], og[:, 0, None], out=gx)
    np.subtract(goals[:, 1], og[:, 1, None], out=gy)
    np.subtract(verts[0], ov[0], out=vx)
    np.subtract(verts[1], ov[1], out=vy)
    for row, (a, b) in ((_GXVX, (gx, vx)), (_GXVY, (gx, vy)), (_GYVX, (gy, vx)), (_GYVY, (gy, vy))):
        np.multiply(a, b, out=out[:, row])
    squares = out[:, _G2V2]
    np.multiply(gx, gx, out=squares)
    squares += gy * gy
    squares += vx * vx + vy * vy
    return out


def _kabsch(sums: list[float]) -> tuple[float, float, float, float]:
    """Weighted 2D Kabsch from the weighted sums of the first nine terms: c, s, tx, ty.

    In 2D the SVD solution has a closed form, ``yaw = atan2(sum a x b, sum a . b)`` over
    centred goal points ``a`` and current points ``b``; it is always a proper rotation,
    so there is no reflection case to fix.
    """
    n, sgx, sgy, svx, svy, sxx, sxy, syx, syy = sums[:9]
    cgx, cgy, cvx, cvy = sgx / n, sgy / n, svx / n, svy / n
    yaw = math.atan2((sxy - n * cgx * cvy) - (syx - n * cgy * cvx),
                     (sxx - n * cgx * cvx) + (syy - n * cgy * cvy))
    c, s = math.cos(yaw), math.sin(yaw)
    return c, s, cvx - (c * cgx - s * cgy), cvy - (s * cgx + c * cgy)


def _residual_coefficients(c: float, s: float, tx: float, ty: float) -> list[float]:
    """Weights of the ten terms giving ``||R g + t - v||^2`` per vertex."""
    return [tx * tx + ty * ty, 2 * (c * tx + s * ty), 2 * (c * ty - s * tx), -2 * tx, -2 * ty,
            -2 * c, -2 * s, 2 * s, -2 * c, 1.0]


def _norm(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """Lengths (B, N) of planar vectors stored as rows (B, 2, N)."""
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


@dataclass(frozen=True, eq=False)
class _Batch:
    """Per-row results of :func:`_align_batch`, in the table frame."""

    yaw: NDArray[np.float64]
    tx: NDArray[np.float64]
    ty: NDArray[np.float64]
    aligned: NDArray[np.float64]
    dist: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    refits: NDArray[np.intp]


def _align_batch(
    goals: NDArray[np.float64], verts: NDArray[np.float64], threshold: float, iterations: int
) -> _Batch:
    """Best alignment of B goals (B, 2, N) onto ``verts`` (2, N) in one pass.

    Coordinates are rows (x then y), not columns: numpy is several times faster along
    long contiguous rows than over pairs. The goal and its mirror share the pass, yet
    each row behaves exactly as if aligned alone: a row whose inlier set stopped
    changing would refit on the same set and get the same transform, so iterating until
    every row has converged costs time, never a different result. The inlier test uses
    the expanded squared residuals (exact up to rounding); reported distances are
    recomputed directly.
    """
    # Sums about the centroids stay well conditioned wherever the garment lies.
    og, ov = goals.mean(axis=2), verts.mean(axis=1)
    terms = _terms(goals, verts, og, ov)
    limit = threshold * threshold

    def fit(weights: NDArray[np.float64]) -> tuple[list[tuple[float, ...]], NDArray[np.float64]]:
        sums = np.matmul(terms, weights[:, :, None])[:, :, 0].tolist()
        poses = [_kabsch(row) for row in sums]
        coefficients = np.array([_residual_coefficients(*pose) for pose in poses])
        return poses, np.matmul(coefficients[:, None, :], terms)[:, 0]

    shape = (goals.shape[0], goals.shape[2])
    inliers = np.ones(shape, dtype=bool)
    poses, d2 = fit(np.ones(shape))
    refits = np.zeros(len(goals), dtype=np.intp)
    for _ in range(iterations):
        candidate = d2 <= limit
        # Too few inliers to fix a rotation: keep the last good fit (and stop that row).
        change = (candidate != inliers).any(axis=1) & (candidate.sum(axis=1) >= MIN_INLIERS)
        if not change.any():
            break
        inliers = np.where(change[:, None], candidate, inliers)
        poses, d2 = fit(inliers.astype(np.float64))
        refits += change

    # Back to the table frame: T(p) = R (p - og) + t + ov.
    c, s, tx, ty = (np.array(col) for col in zip(*poses))
    tx = tx + ov[0] - (c * og[:, 0] - s * og[:, 1])
    ty = ty + ov[1] - (s * og[:, 0] + c * og[:, 1])
    aligned = np.empty_like(goals)
    aligned[:, 0] = c[:, None] * goals[:, 0] - s[:, None] * goals[:, 1] + tx[:, None]
    aligned[:, 1] = s[:, None] * goals[:, 0] + c[:, None] * goals[:, 1] + ty[:, None]
    dist = _norm(aligned - verts)
    return _Batch(np.arctan2(s, c), tx, ty, aligned, dist, inliers, refits)


def _check_fit_params(tau: float, iterations: int) -> None:
    if not tau > 0:
        raise ValueError(f"tau must be positive, got {tau}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")


def best_alignment(
    goal: ArrayLike,
    verts: ArrayLike,
    *,
    scale: float,
    tau: float = PAPER_TAU,
    iterations: int = 5,
) -> Alignment:
    """Rigid planar (x, y, yaw) fit of the goal onto the current vertices, outliers out.

    Heights are dropped. A Kabsch fit on all points comes first; then up to
    ``iterations`` refits, each on the vertices with ``||T(g)_i - v_i|| <= tau * scale``
    under the previous fit (the public implementation does 5). It stops early once the
    inlier set stops changing, since a refit on the same set gives the same ``T``; it
    also stops, keeping the last fit, when fewer than 3 vertices would remain.

    Args:
        goal: (N, 2) or (N, 3) goal vertices ``g``.
        verts: (N, 2) or (N, 3) current vertices ``v``, same indexing.
        scale: The normaliser ``sqrt(h * w)`` (see :func:`canonical_scale`).
        tau: Inlier threshold in units of ``scale``.
        iterations: Most filtered refits; 0 gives the plain, unfiltered fit.

    Returns:
        The :class:`Alignment`: ``T``, ``g' = T(g)``, the inliers and the refit count.
    """
    _check_fit_params(tau, iterations)
    g, v = _pair(goal, verts)
    rows = np.ascontiguousarray(g.T[None])  # (1, 2, N): see _align_batch
    b = _align_batch(rows, np.ascontiguousarray(v.T), tau * scale, iterations)
    return Alignment(
        transform=PlanarTransform(float(b.yaw[0]), (float(b.tx[0]), float(b.ty[0]))),
        aligned=np.ascontiguousarray(b.aligned[0].T),
        inliers=b.inliers[0],
        refits=int(b.refits[0]),
    )


# ----------------------------------------------------------------------------- rewards
def rewards(
    verts: ArrayLike,
    goal: ArrayLike,
    *,
    canonical: ArrayLike | None = None,
    size: tuple[float, float] | None = None,
    alpha: float = PAPER_ALPHA,
    tau: float = PAPER_TAU,
    mirror: bool = True,
    mirror_index: ArrayLike | None = None,
    goal_pose: tuple[float, float, float] | None = None,
    iterations: int = 5,
    select: Literal["ca", "unf"] = "ca",
) -> Rewards:
    """R_unf, R_C, R_A and R_CA of the current vertices against the goal (distances).

    Values are non-negative, normalised by ``sqrt(h * w)`` of the canonical garment, and
    lower is better (the paper's rewards are their negatives). Defaults are the paper's
    (``alpha = 0.6``, ``tau = 0.3``); pass :data:`IMPLEMENTATION_ALPHA` for the public
    implementation's weighting.

    With ``mirror`` the goal's left-right mirror is scored too and the better of the two
    (lower ``r_ca``, or ``r_unf`` with ``select="unf"``) is reported, every term from
    that one branch. The mirror comes from ``mirror_index`` if given, else from the
    correspondence of ``canonical`` (computed once per garment and cached), else from
    reflecting about the goal's axis given by ``goal_pose``.

    Args:
        verts: (N, 2) or (N, 3) current vertices ``v`` (z, the height, is dropped).
        goal: (N, 2) or (N, 3) canonical vertices at the goal pose ``g``, same indexing.
        canonical: The canonical garment's vertices (its own frame); sets the scale.
        size: ``(h, w)`` of the canonical bounding box, instead of ``canonical``.
        alpha: Weight of R_A in R_CA.
        tau: Outlier threshold of the best alignment, in units of the scale.
        mirror: Also score the goal's mirror and keep the better.
        mirror_index: Vertex correspondence of the mirror (see
            :func:`mirror_correspondence`).
        goal_pose: ``(x, y, theta)`` of the goal, for mirroring without a correspondence.
        iterations: Most filtered refits of the best alignment.
        select: Which term picks between the goal and its mirror.

    Returns:
        The :class:`Rewards`.

    Raises:
        ValueError: On bad shapes, a missing or degenerate scale, or ``mirror`` without
            any of ``mirror_index``, ``canonical`` and ``goal_pose``.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    if select not in ("ca", "unf"):
        raise ValueError(f"select must be 'ca' or 'unf', got {select!r}")
    _check_fit_params(tau, iterations)
    g, v = _pair(goal, verts)
    scale = _resolve_scale(canonical, size)

    goals = [g]
    if mirror:
        if mirror_index is None and canonical is not None:
            c = np.ascontiguousarray(canonical, dtype=np.float64)
            if len(c) != len(g):
                raise ValueError(f"canonical has {len(c)} vertices, goal has {len(g)}")
            mirror_index = _cached_mirror_index(c.tobytes(), c.shape)
        goals.append(mirrored_goal(g, mirror_index=mirror_index, goal_pose=goal_pose))
    stacked = np.empty((len(goals), 2, len(g)))  # rows, C-ordered: see _align_batch
    for row, goal_xy in zip(stacked, goals):
        row[:] = goal_xy.T
    vt = np.ascontiguousarray(v.T)

    b = _align_batch(stacked, vt, tau * scale, iterations)
    r_unf = _norm(stacked - vt).mean(axis=1) / scale
    r_c = b.dist.mean(axis=1) / scale
    r_a = _norm(b.aligned - stacked).mean(axis=1) / scale
    r_ca = (1.0 - alpha) * r_c + alpha * r_a
    key = r_ca if select == "ca" else r_unf
    k = int(np.argmin(key))  # ties keep the goal itself (index 0)
    return Rewards(
        r_unf=float(r_unf[k]),
        r_c=float(r_c[k]),
        r_a=float(r_a[k]),
        r_ca=float(r_ca[k]),
        alpha=float(alpha),
        transform=PlanarTransform(float(b.yaw[k]), (float(b.tx[k]), float(b.ty[k]))),
        mirrored=k == 1,
        inlier_fraction=float(b.inliers[k].mean()),
        scale=scale,
    )


def delta_rewards(before: Rewards, after: Rewards, scale: float = DELTA_REWARD_SCALE) -> DeltaRewards:
    """Training targets of one action: ``(before - after) / scale``, per term.

    Positive means the action reduced the distance (a better state). ``gamma = 0`` in
    Cloth Funnels, so this is the whole target. The public implementation divides every
    term but R_unf by 0.072 (R_unf by 0.1288); here one ``scale`` serves all.

    Args:
        before: Rewards of the state before the action.
        after: Rewards of the state after it.
        scale: Divisor.

    Returns:
        The :class:`DeltaRewards`.

    Raises:
        ValueError: If ``scale`` is not positive or the two used different ``alpha``.
    """
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    if before.alpha != after.alpha:
        raise ValueError(f"before and after use different alpha: {before.alpha} != {after.alpha}")
    return DeltaRewards(
        unf=(before.r_unf - after.r_unf) / scale,
        c=(before.r_c - after.r_c) / scale,
        a=(before.r_a - after.r_a) / scale,
        ca=(before.r_ca - after.r_ca) / scale,
    )
