"""IoU, coverage and the RGB cloth mask on constructed masks and synthetic images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from funnels.perception.masks import cloth_mask, color_distance, estimate_table_color
from funnels.perception.metrics import coverage, iou


def rect(shape: tuple[int, int], top: int, left: int, h: int, w: int) -> np.ndarray:
    m = np.zeros(shape, dtype=bool)
    m[top : top + h, left : left + w] = True
    return m


# ----------------------------------------------------------------------------- iou, coverage
def test_iou_and_coverage_of_overlapping_rectangles() -> None:
    goal = rect((50, 60), 10, 10, 20, 30)  # 600 px
    current = rect((50, 60), 20, 25, 20, 20)  # 400 px, overlap 10 x 15 = 150
    assert iou(current, goal) == pytest.approx(150 / (600 + 400 - 150))
    assert iou(goal, current) == iou(current, goal)
    assert coverage(current, goal) == pytest.approx(400 / 600)


def test_identical_disjoint_and_shifted_masks() -> None:
    goal = rect((40, 40), 5, 5, 10, 10)
    assert iou(goal, goal) == 1.0 and coverage(goal, goal) == 1.0
    far = rect((40, 40), 25, 25, 10, 10)
    assert iou(far, goal) == 0.0
    assert coverage(far, goal) == 1.0  # coverage ignores where the cloth lies
    assert iou(np.zeros((4, 4), bool), np.zeros((4, 4), bool)) == 1.0
    assert coverage(np.zeros((40, 40), bool), goal) == 0.0


def test_non_bool_masks_count_non_zero_pixels() -> None:
    goal = rect((30, 30), 0, 0, 10, 10)
    current = rect((30, 30), 5, 0, 10, 10)
    assert iou(current.astype(np.uint8) * 255, goal.astype(int)) == pytest.approx(50 / 150)
    assert coverage(current.astype(np.float32), goal) == 1.0


def test_metric_errors() -> None:
    with pytest.raises(ValueError, match="one shape"):
        iou(np.zeros((3, 3), bool), np.zeros((3, 4), bool))
    with pytest.raises(ValueError, match="2D"):
        coverage(np.zeros((3, 3, 1), bool), np.zeros((3, 3, 1), bool))
    with pytest.raises(ValueError, match="empty"):
        coverage(np.ones((3, 3), bool), np.zeros((3, 3), bool))


# ----------------------------------------------------------------------------- cloth mask
TABLE = (196, 170, 128)  # a wooden table
SHIRT = (52, 86, 170)  # blue
PANTS = (150, 46, 58)  # red


def synthetic_scene(seed: int, noise: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
    """A shirt polygon and a pants polygon on the table, with Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    h, w = 192, 256
    img = np.empty((h, w, 3), np.float64)
    img[:] = TABLE
    shirt = np.array([[40, 40], [120, 40], [150, 70], [135, 85], [115, 70], [115, 150],
                      [45, 150], [45, 70], [25, 85], [10, 70]]) + (rng.integers(0, 20), 10)
    pants = np.array([[170, 30], [235, 30], [245, 170], [212, 170], [203, 80], [195, 170],
                      [160, 170]]) + (0, rng.integers(0, 10))
    truth = np.zeros((h, w), np.uint8)
    for poly, color in ((shirt, SHIRT), (pants, PANTS)):
        layer = np.zeros((h, w), np.uint8)
        cv2.fillPoly(layer, [poly.astype(np.int32)], 1)
        img[layer == 1] = color
        truth |= layer
    img += rng.normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), truth.astype(bool)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("table_color", [TABLE, None], ids=["given", "from-border"])
def test_cloth_mask_recovers_the_cloth(seed: int, table_color: tuple | None) -> None:
    img, truth = synthetic_scene(seed)
    mask = cloth_mask(img, table_color)
    assert mask.dtype == bool and mask.shape == truth.shape
    assert iou(mask, truth) >= 0.95
    assert coverage(mask, truth) == pytest.approx(1.0, abs=0.05)


def test_cloth_mask_accepts_float_images() -> None:
    img, truth = synthetic_scene(7)
    np.testing.assert_array_equal(cloth_mask(img / 255.0, TABLE), cloth_mask(img, TABLE))


def test_cleanup_is_what_removes_the_noise() -> None:
    img, truth = synthetic_scene(1, noise=25.0)
    raw = cloth_mask(img, TABLE, blur=0, open_px=0, close_px=0, min_area=0.0)
    clean = cloth_mask(img, TABLE)
    assert iou(clean, truth) >= 0.95
    assert iou(clean, truth) > iou(raw, truth)


def test_an_ironing_board_is_not_cloth() -> None:
    """The sim's board colour under part of the scene: with it named, the mask is the cloth
    alone (without, the board counts as cloth, and an ironing funnel's IoU never reached
    its threshold)."""
    from funnels.robots.sim.camera import BOARD_RGB

    img, truth = synthetic_scene(3)
    board = np.zeros(truth.shape, bool)
    board[:, 20:160] = True
    noise = np.random.default_rng(3).normal(0, 12.0, img.shape)
    img[board & ~truth] = np.clip(np.rint(BOARD_RGB + noise[board & ~truth]), 0, 255)
    assert iou(cloth_mask(img, TABLE), truth) < 0.7
    assert iou(cloth_mask(img, TABLE, also_background=[BOARD_RGB]), truth) >= 0.95


def test_a_shadow_on_the_table_is_not_cloth() -> None:
    img, truth = synthetic_scene(2)
    shade = np.zeros(truth.shape, bool)
    shade[:, :60] = True  # a darker band over part of the table (and the shirt)
    img = img.astype(np.float64)
    img[shade] *= 0.8
    mask = cloth_mask(np.clip(img, 0, 255).astype(np.uint8), TABLE)
    assert iou(mask, truth) >= 0.95


def test_estimate_table_color_ignores_cloth_at_the_border() -> None:
    img, _ = synthetic_scene(0)
    img[:40, :] = SHIRT  # the shirt covers a good part of the top edge
    estimate = np.array(estimate_table_color(img))
    assert np.abs(estimate - TABLE).max() < 6


def test_color_distance_is_zero_at_the_colour_and_grows_with_difference() -> None:
    img = np.array([[TABLE, SHIRT, (255, 255, 255)]], dtype=np.uint8)
    d = color_distance(img, TABLE)
    assert d.shape == (1, 3)
    assert d[0, 0] == pytest.approx(0.0, abs=1e-3)
    assert d[0, 1] > 40 and d[0, 2] > 15


def test_cloth_mask_rejects_bad_images() -> None:
    with pytest.raises(ValueError, match="shape"):
        cloth_mask(np.zeros((8, 8), np.uint8))
    with pytest.raises(ValueError, match="uint8 or float"):
        cloth_mask(np.zeros((8, 8, 3), np.int32))
