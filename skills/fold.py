"""Folding heuristics of Cloth Funnels, which need only a few keypoints because the garment
has been canonicalized first.

- ``fold_sleeves``: one dual-arm pick&place, sleeve ends to the 1/4 and 3/4 points of the
  waist line, each place point kept within arm length of its shoulder (arm length: the
  shorter of the two sleeve-shoulder distances), so a sleeve is never stretched.
- ``fold_half``: shoulders onto the waist corners.
- ``fold_pants``: the left leg onto the right one (waist corner and leg end together).

Each refuses with a clear FAILURE when a keypoint it needs is missing or the set is
implausible (left and right swapped or crossing, degenerate widths), instead of flailing.

Keypoints are detected once, on the flat garment; a fold moves the cloth under the next
fold's picks (the sleeve fold drags the shoulders in). So each skill looks again just
before it acts and moves every pick onto the cloth it sees now (``grasp_on_cloth``), as a
gripper descending on the table would need, and lays each place on top of the cloth it
sees under it (``places_on_cloth``).
"""

from __future__ import annotations

from dataclasses import replace

from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from funnels.behaviours.behaviour import SkillError
from funnels.behaviours.registry import Input, register
from funnels.perception.keypoint_model import snap_to_mask
from funnels.robots.base import DualPickPlace, Observation
from funnels.skills.measure import observed_mask
from funnels.skills.motion import ActionSkill


FOLD_SPEED = 0.3
"""The folds' peak speed while holding the cloth (m/s). Their lift, carry and lower are most
of a fold's physics (at 1/480 s): on 13 funnelled hard shirts (bench/fold_speed.py) 0.3
folded as many as 0.2 (12) in 0.71x the wall time; 0.4 blew one half fold up (11)."""


class FoldParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    keypoints: dict[str, Any] = Input(description="from detect_keypoints: {'points': {name: [x, y, z]}, ...}")
    lift: float = Field(0.12, gt=0, le=0.5, description="lift height while carrying (m)")
    speed: float = Field(FOLD_SPEED, gt=0, le=1.0, description="peak speed while holding the cloth: lift, carry, "
                         "lower (m/s)")
    look_again: bool = Field(True, description="observe before acting and move each pick onto the cloth seen now "
                             "(false: act on the keypoints as detected)")
    inset: float = Field(0.01, ge=0, le=0.05, description="picks land at least this far inside the cloth's outline (m)")
    max_shift: float = Field(0.12, gt=0, le=0.3, description="the farthest a pick is moved onto the cloth seen now (m)")
    # At table height, the half fold pushed the shoulders 3-5 cm into the stack the sleeve
    # fold left (1.6-5.4 cm high in the sim), and they sprang 4-7 cm back after the release.
    place_on_cloth: bool = Field(True, description="with look_again: lay each place on the top of the cloth seen "
                                 "under it (false: at table height)")


def points_of(keypoints: dict[str, Any], names: tuple[str, ...], who: str) -> dict[str, np.ndarray]:
    """The named keypoints as (3,) arrays, or a SkillError naming what is missing."""
    points = keypoints.get("points", keypoints)
    missing = [n for n in names if n not in points or points[n] is None]
    if missing:
        raise SkillError(f"{who} needs keypoints {', '.join(missing)}, which were not detected")
    out = {n: np.asarray(points[n], dtype=np.float64)[:3] for n in names}
    bad = [n for n, p in out.items() if p.shape != (3,) or not np.all(np.isfinite(p))]
    if bad:
        raise SkillError(f"{who}: keypoints {', '.join(bad)} are not finite 3D points")
    return out


def side_of(axis_from: np.ndarray, axis_to: np.ndarray, point: np.ndarray) -> float:
    """> 0 when ``point`` is left of the axis (looking from ``axis_from`` to ``axis_to``)."""
    a = axis_to[:2] - axis_from[:2]
    b = point[:2] - axis_from[:2]
    return float(a[0] * b[1] - a[1] * b[0])


def check_sides(p: dict[str, np.ndarray], pairs: list[tuple[str, str]], who: str) -> dict[str, np.ndarray]:
    """Left keypoints must lie left of the body axis (waist -> shoulders), right ones right.

    A garment canonicalized mirrored (flipped over, which the symmetric reward accepts)
    has every pair swapped: it is relabelled by side. Pairs that disagree are refused.
    """
    bottom = (p[pairs[-1][0]] + p[pairs[-1][1]]) / 2
    top = (p[pairs[0][0]] + p[pairs[0][1]]) / 2
    if np.linalg.norm(top[:2] - bottom[:2]) < 0.05:
        raise SkillError(f"{who}: the garment's body axis is degenerate (top and bottom keypoints coincide)")
    signs = []
    for left, right in pairs:
        if np.linalg.norm(p[left][:2] - p[right][:2]) < 0.04:
            raise SkillError(f"{who}: {left} and {right} are implausibly close")
        # "left" is the garment's own -x side: looking up its body axis, it is on the left.
        sl, sr = side_of(bottom, top, p[left]), side_of(bottom, top, p[right])
        if sl * sr >= 0:
            raise SkillError(f"{who}: keypoints {left} and {right} are on the same side of the body axis")
        signs.append(sl > 0)
    if all(signs):
        return p
    if not any(signs):  # mirrored as a whole: swap every pair
        out = dict(p)
        for left, right in pairs:
            out[left], out[right] = p[right], p[left]
        return out
    swapped = [f"{l}/{r}" for (l, r), ok in zip(pairs, signs) if not ok]
    raise SkillError(f"{who}: keypoints {', '.join(swapped)} are swapped relative to the others (crossing)")


def dual(left: tuple[np.ndarray, np.ndarray], right: tuple[np.ndarray, np.ndarray], lift: float) -> DualPickPlace:
    """A DualPickPlace with each pair given to the arm on its side (the left arm is at -x)."""
    if left[0][0] > right[0][0]:
        left, right = right, left

    def pt(v: np.ndarray, z: float | None = None) -> tuple[float, float, float]:
        return (float(v[0]), float(v[1]), float(v[2] if z is None else z))

    return DualPickPlace(left=(pt(left[0]), pt(left[1], 0.0)), right=(pt(right[0]), pt(right[1], 0.0)), lift=lift)


SHIRT = ("left_sleeve", "right_sleeve", "left_shoulder", "right_shoulder", "left_waist", "right_waist")


def sleeve_fold_targets(p: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Where the sleeve ends go: the waist line's 1/4 and 3/4 points, pulled back to
    within arm length of their shoulders."""
    wl, wr = p["left_waist"], p["right_waist"]
    targets = [wl + 0.25 * (wr - wl), wl + 0.75 * (wr - wl)]
    arm = min(np.linalg.norm(p["left_sleeve"][:2] - p["left_shoulder"][:2]),
              np.linalg.norm(p["right_sleeve"][:2] - p["right_shoulder"][:2]))
    out = []
    for target, shoulder in zip(targets, (p["left_shoulder"], p["right_shoulder"])):
        offset = target[:2] - shoulder[:2]
        dist = float(np.linalg.norm(offset))
        if dist > arm:
            target = target.copy()
            target[:2] = shoulder[:2] + offset * (arm / dist)
        out.append(target)
    return out[0], out[1]


def plan_fold_sleeves(keypoints: dict[str, Any], lift: float) -> DualPickPlace:
    """The sleeve fold from a shirt's keypoints (SkillError when they are implausible)."""
    p = points_of(keypoints, SHIRT, "fold_sleeves")
    p = check_sides(p, [("left_shoulder", "right_shoulder"), ("left_sleeve", "right_sleeve"),
                        ("left_waist", "right_waist")], "fold_sleeves")
    to_left, to_right = sleeve_fold_targets(p)
    return dual((p["left_sleeve"], to_left), (p["right_sleeve"], to_right), lift)


def plan_fold_half(keypoints: dict[str, Any], lift: float) -> DualPickPlace:
    """Shoulders onto waist corners."""
    names = ("left_shoulder", "right_shoulder", "left_waist", "right_waist")
    p = points_of(keypoints, names, "fold_half")
    p = check_sides(p, [("left_shoulder", "right_shoulder"), ("left_waist", "right_waist")], "fold_half")
    return dual((p["left_shoulder"], p["left_waist"]), (p["right_shoulder"], p["right_waist"]), lift)


def plan_fold_pants(keypoints: dict[str, Any], lift: float) -> DualPickPlace:
    """The left waist corner and leg end onto the right ones: one arm per pick."""
    names = ("left_waist", "right_waist", "left_leg", "right_leg")
    p = points_of(keypoints, names, "fold_pants")
    p = check_sides(p, [("left_waist", "right_waist"), ("left_leg", "right_leg")], "fold_pants")
    return DualPickPlace(
        left=(tuple(map(float, p["left_waist"])), (float(p["right_waist"][0]), float(p["right_waist"][1]), 0.0)),
        right=(tuple(map(float, p["left_leg"])), (float(p["right_leg"][0]), float(p["right_leg"][1]), 0.0)),
        lift=lift,
    )


def grasp_on_cloth(action: DualPickPlace, obs: Observation, *, inset: float, max_shift: float,
                   who: str) -> DualPickPlace:
    """``action`` with each pick moved onto the cloth in ``obs``: to the nearest pixel at
    least ``inset`` inside the cloth mask (a pick already there keeps its place), lifted to
    the cloth's surface with the depth image. A pick that would move more than
    ``max_shift`` is refused: the garment is not where its keypoints say."""
    mask = observed_mask(obs)
    metres_per_px = obs.camera.metres_per_pixel()
    radius = int(round(inset / metres_per_px))
    if radius > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        inner = cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
        mask = inner if inner.any() else mask
    if not mask.any():
        raise SkillError(f"{who}: no cloth in view")

    def on_cloth(arm: str, pick: tuple[float, float, float]) -> tuple[float, float, float]:
        snapped, moved = snap_to_mask(obs.camera.table_to_pixel(np.array([pick])), mask)
        shift = float(moved[0]) * metres_per_px
        if shift > max_shift:
            raise SkillError(f"{who}: the {arm} pick at {np.round(pick, 3).tolist()} is {shift * 100:.0f} cm from "
                             f"the cloth now (max_shift {max_shift * 100:.0f} cm)")
        point = obs.camera.pixel_to_table(snapped, obs.depth)[0]
        return (float(point[0]), float(point[1]), float(point[2]))

    return replace(action, left=(on_cloth("left", action.left[0]), action.left[1]),
                   right=(on_cloth("right", action.right[0]), action.right[1]))


def places_on_cloth(action: DualPickPlace, obs: Observation, radius: float = 0.01) -> DualPickPlace:
    """``action`` with each place raised to the top of the cloth under it now (the highest
    point of the depth image within ``radius``; the table where there is none). A place at
    table height pushed the carried layer 3-5 cm into the folded stack beneath it, which
    threw it back 4-7 cm and up after the release (fold table, second set, task 39)."""
    px = max(1, int(round(radius / obs.camera.metres_per_pixel())))
    h, w = obs.depth.shape[:2]

    def on_top(place: tuple[float, float, float]) -> tuple[float, float, float]:
        col, row = np.round(obs.camera.table_to_pixel(np.array([place]))[0]).astype(int)
        rows, cols = np.mgrid[max(0, row - px):min(h, row + px + 1), max(0, col - px):min(w, col + px + 1)]
        near = (rows - row) ** 2 + (cols - col) ** 2 <= px * px
        d = obs.depth[rows, cols]
        near &= np.isfinite(d) & (d > 0)  # a depth camera's holes read 0 (a point at the camera)
        if not near.any():  # off the image or no depth there: nothing seen to lay it on
            return place
        heights = obs.camera.pixel_to_table(np.stack([cols[near], rows[near]], axis=1), obs.depth)[:, 2]
        return (place[0], place[1], max(place[2], float(heights.max())))

    return replace(action, left=(action.left[0], on_top(action.left[1])),
                   right=(action.right[0], on_top(action.right[1])))


class FoldSkill(ActionSkill):
    """A fold: plans from the keypoints, then puts each pick on the cloth seen now."""

    def plan_from(self, keypoints: dict[str, Any], lift: float) -> DualPickPlace:
        raise NotImplementedError

    def plan(self) -> DualPickPlace:
        p: FoldParams = self.params  # type: ignore[assignment]
        action = replace(self.plan_from(self.read("keypoints"), p.lift), speed=p.speed)
        if not p.look_again:
            return action
        obs = self.backend.observe()
        self.log.image("camera/rgb", obs.rgb)  # what this fold planned from: the last one's result
        action = grasp_on_cloth(action, obs, inset=p.inset, max_shift=p.max_shift, who=self.name)
        return places_on_cloth(action, obs) if p.place_on_cloth else action


@register("fold_sleeves", params=FoldParams)
class FoldSleeves(FoldSkill):
    """Fold both sleeves in: sleeve ends to the 1/4 and 3/4 points of the waist line."""

    plan_from = staticmethod(plan_fold_sleeves)


@register("fold_half", params=FoldParams)
class FoldHalf(FoldSkill):
    """Fold the shirt in half: shoulders onto the waist corners."""

    plan_from = staticmethod(plan_fold_half)


@register("fold_pants", params=FoldParams)
class FoldPants(FoldSkill):
    """Fold pants in half lengthwise: the left waist corner and leg end onto the right ones."""

    plan_from = staticmethod(plan_fold_pants)


# The fold sequences per garment: the tree nodes in order (what `funnels eval fold` runs)
# and their skills (whose planners and defaults the reference fold replays on the
# canonical garment).
FOLD_SEQUENCES: dict[str, tuple[tuple[str, type[FoldSkill]], ...]] = {
    "shirt": (("fold_sleeves", FoldSleeves), ("fold_half", FoldHalf)),
    "pants": (("fold_pants", FoldPants),),
}
