"""Cloth mask from a top-down RGB image alone, as on the real robot (no depth, no sim).

A pixel is cloth when its colour is far enough from the table's in CIE Lab, where
Euclidean distance roughly follows perceived difference, so one threshold serves
colourful and grey garments alike. Lightness is down-weighted because shadows and
uneven lighting on a real table change mostly L, not a and b. A median blur before, and
an opening, a closing and a small-blob filter after, clean up sensor noise.

The table colour is an argument; left as None it is estimated from the image border,
which works wherever the garment does not cover most of the border (the workspace is
larger than the garment), in simulation and on the real table alike.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

Color = tuple[float, float, float]


def _rgb8(rgb: ArrayLike) -> NDArray[np.uint8]:
    """The image as contiguous uint8 RGB; float images are read as [0, 1]."""
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb must have shape (H, W, 3), got {img.shape}")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if np.issubdtype(img.dtype, np.floating):
        return np.ascontiguousarray(np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8))
    raise ValueError(f"rgb must be uint8 or float in [0, 1], got {img.dtype}")


def _lab(rgb8: NDArray[np.uint8]) -> NDArray[np.float32]:
    # From float input OpenCV returns true CIE units: L in [0, 100], a and b about +-127.
    return cv2.cvtColor(rgb8.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def estimate_table_color(rgb: ArrayLike, *, border: int = 8, tolerance: float = 15.0) -> Color:
    """The table's colour, estimated from the image's outer ``border`` pixels.

    Starts from the per-channel median of the border, then twice keeps only the border
    pixels within ``tolerance`` (Lab) of the estimate and takes their median again: a
    plain median is pulled towards cloth that covers part of the border, the trimmed
    one is not, as long as the table holds the larger share.

    Args:
        rgb: (H, W, 3) RGB image, uint8 or float in [0, 1].
        border: Width of the frame sampled, in pixels.
        tolerance: Lab distance of border pixels still counted as table.

    Returns:
        The table colour as 0-255 RGB floats.
    """
    img = _rgb8(rgb)
    h, w = img.shape[:2]
    b = max(1, min(border, h // 2, w // 2))
    ring = np.concatenate(
        [img[:b].reshape(-1, 3), img[-b:].reshape(-1, 3),
         img[b:-b, :b].reshape(-1, 3), img[b:-b, -b:].reshape(-1, 3)]
    )
    lab = _lab(ring[None])[0]
    keep = np.ones(len(ring), dtype=bool)
    for _ in range(2):
        centre = np.median(lab[keep], axis=0)
        near = np.linalg.norm(lab - centre, axis=1) <= tolerance
        if not near.any():
            break
        keep = near
    r, g, bl = np.median(ring[keep], axis=0)
    return float(r), float(g), float(bl)


def color_distance(
    rgb: ArrayLike, color: Color, *, lightness_weight: float = 0.5
) -> NDArray[np.float32]:
    """Per-pixel Lab distance (delta E 1976, L scaled by ``lightness_weight``) to a colour.

    Args:
        rgb: (H, W, 3) RGB image, uint8 or float in [0, 1].
        color: Reference colour, 0-255 RGB.
        lightness_weight: Factor on the L difference; 1 gives plain delta E.

    Returns:
        (H, W) float32 distances.
    """
    lab = _lab(_rgb8(rgb))
    ref = _lab(np.asarray(color, dtype=np.float64).clip(0, 255).round().astype(np.uint8)[None, None])
    diff = lab - ref[0, 0]
    diff[..., 0] *= lightness_weight
    return np.sqrt(np.einsum("hwc,hwc->hw", diff, diff))


def _disk(px: int) -> NDArray[np.uint8]:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (px, px))


def cloth_mask(
    rgb: ArrayLike,
    table_color: Color | None = None,
    *,
    threshold: float = 15.0,
    lightness_weight: float = 0.5,
    blur: int = 5,
    open_px: int = 3,
    close_px: int = 5,
    min_area: float = 1e-3,
    border: int = 8,
    also_background: Sequence[Color] = (),
) -> NDArray[np.bool_]:
    """Cloth mask of a top-down RGB image: pixels whose colour differs from the table's
    (and from every colour in ``also_background``: an ironing board is not cloth).

    Args:
        rgb: (H, W, 3) RGB image, uint8 or float in [0, 1].
        table_color: Table colour, 0-255 RGB; None estimates it from the image border.
        threshold: Lab distance (see :func:`color_distance`) above which a pixel is cloth.
        lightness_weight: Factor on the lightness difference (shadows change mostly L).
        blur: Median blur aperture before the colour test (odd; 0 or 1 for none).
        open_px: Opening diameter removing specks (0 for none).
        close_px: Closing diameter filling pinholes (0 for none).
        min_area: Connected blobs smaller than this fraction of the image are dropped.
        border: Border width used when estimating the table colour.
        also_background: Further 0-255 RGB colours that are not cloth (a board, a tray).

    Returns:
        (H, W) bool mask, True on cloth.
    """
    img = _rgb8(rgb)
    if table_color is None:
        table_color = estimate_table_color(img, border=border)
    if blur > 1:
        img = cv2.medianBlur(img, blur | 1)
    mask = (color_distance(img, table_color, lightness_weight=lightness_weight) > threshold)
    for colour in also_background:
        mask &= color_distance(img, colour, lightness_weight=lightness_weight) > threshold
    mask = mask.astype(np.uint8)
    if open_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(open_px))
    if close_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(close_px))
    return _drop_small_blobs(mask, min_area * mask.size)


def _drop_small_blobs(mask: NDArray[np.uint8], min_pixels: float) -> NDArray[np.bool_]:
    if min_pixels <= 1:
        return mask.astype(bool)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_pixels
    keep[0] = False  # label 0 is the background
    return keep[labels]
