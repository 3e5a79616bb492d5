"""``detect_keypoints``: the garment's keypoints in the table frame, for fold and iron skills.

One observation, one tick: detect the category's keypoints in the camera image, move
each to the cloth, lift it to 3D with the depth image, check that together they could be
a canonicalized garment, and write them to the blackboard. Three detectors:

* ``template`` (default): register the category's canonical outline to the cloth mask
  and carry its keypoints over (:func:`funnels.perception.keypoint_model.fit_template`);
  no training, any backend. Assumes the garment is canonicalized and front up.
* ``learned``: the paper's DeepLabv3 heatmap detector from a checkpoint (default
  ``skills/checkpoints/keypoints_{category}.pt``; train one with ``train_keypoints``).
* ``truth``: the simulator's keypoint vertices (sim only).

The blackboard value (the ``keypoints`` output, default ``{keypoints}``) is a plain dict::

    {
        "category": "shirt",
        "detector": "template",
        "score": 0.96,                      # template: IoU of the fitted outline with the
                                            # mask; learned: mean heatmap confidence; truth: 1
        "points": {"left_sleeve": [x, y, z], ...},   # table frame, metres
        "pixels": {"left_sleeve": [col, row], ...},  # in the observation's image
        "image_size": [width, height],
        "time": 12.3,                       # the observation's clock
    }

Downstream skills read ``keypoints["points"]["left_sleeve"]``; conditions can too
(``keypoints['score'] > 0.9``). The node FAILS, with the reason, when keypoints are
missing or implausible: off the cloth, a left/right pair swapped or crossing, or
distances far from the template's (:func:`~funnels.perception.keypoint_model.check_keypoints`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from funnels.behaviours.behaviour import FunnelsBehaviour, SkillError
from funnels.behaviours.registry import Output, register
from funnels.perception.keypoint_model import (
    CheckpointError,
    GarmentTemplate,
    KeypointError,
    KeypointModel,
    Plausibility,
    check_keypoints,
    fit_template,
    names_for,
    outward_normals,
    snap_along_normals,
    snap_to_mask,
)
from funnels.robots.base import CameraModel, Observation, PrivilegedStateMissing, require_truth
from funnels.skills import CHECKPOINTS, resolve_checkpoint_path
from funnels.skills.measure import observed_mask


Detector = Literal["template", "learned", "truth"]


def default_checkpoint(category: str) -> Path:
    """The shipped checkpoint of ``category``'s learned detector."""
    return CHECKPOINTS / f"keypoints_{category}.pt"


def resolve_checkpoint(path: str | None, category: str) -> Path:
    """``path`` as given (relative to the working directory), else in the shipped
    checkpoints folder; None: the category's shipped checkpoint."""
    return default_checkpoint(category) if path is None else resolve_checkpoint_path(path)


def detect_keypoints(
    obs: Observation,
    *,
    detector: Detector = "template",
    category: str | None = None,
    model: KeypointModel | None = None,
    template: GarmentTemplate | None = None,
    max_deviation: float = 0.2,
    max_off_cloth: float = 0.10,
    min_iou: float = 0.6,
    min_confidence: float = 0.1,
) -> dict[str, Any]:
    """The garment's keypoints in ``obs``, as the blackboard value (see the module docstring).

    Args:
        obs: one observation (RGB, depth, camera; truth on the sim).
        detector: ``"template"``, ``"learned"`` or ``"truth"``.
        category: the garment's category (None: the simulator's truth).
        model: the learned detector (default: the category's shipped checkpoint).
        template: the category's template (default: built for it).
        max_deviation: largest distance of one keypoint from where the template puts it
            given the others, as a fraction of the garment's size.
        max_off_cloth: farthest a detected keypoint may lie off the cloth mask (m), before
            it is moved onto the cloth. The template's corners are sharper than settled
            cloth: up to 3.5 cm past a rounded cuff on canonical shirts (0.03 refused 1 of
            24 unseen ones), and a flung shirt's cuffs droop or tuck under, leaving the
            template's sleeve end 7.3-8.5 cm off the cloth after the funnel in 6 of 12
            hard tasks (crumpled shirts: 12-21 cm; measured with bench/fold_table.py);
            template keypoints are moved onto the cloth from as far. The distance check
            still catches a keypoint on the wrong part.
        min_iou: template: least IoU of the fitted outline with the cloth mask.
        min_confidence: learned: least mean heatmap confidence.

    Raises:
        KeypointError: missing or implausible keypoints, a garment that does not fit.
        CheckpointError: the learned detector's checkpoint cannot be used.
        PrivilegedStateMissing: ``truth`` (or no ``category``) on a backend without truth.
    """
    if category is None:
        category = str(require_truth(obs, "category", "detect_keypoints without 'category'"))
    names = names_for(category)
    if detector == "truth":  # before the mask: on a real robot this is the error to report
        kp = require_truth(obs, "keypoints", "detect_keypoints (detector: truth)")
        missing = [n for n in names if n not in kp]
        if missing:
            raise KeypointError(f"the simulator reports no {', '.join(missing)}")
    mask = observed_mask(obs)
    if not mask.any():
        raise KeypointError("no cloth in view")
    m_per_px = obs.camera.metres_per_pixel()
    template = template or GarmentTemplate(category)
    if detector == "truth":
        points = np.array([np.asarray(kp[n], dtype=np.float64) for n in names])
        if _flipped(names, points, template):  # lying back up: name the sides as seen
            points = points[[names.index(_twin(n)) for n in names]]
        raw = pixels = obs.camera.table_to_pixel(points)
        score = 1.0
    elif detector == "template":
        height = _cloth_height(obs, mask)
        fit = fit_template(mask, obs.camera, category, height=height, template=template)
        if fit.iou < min_iou:
            raise KeypointError(f"the garment does not match the {category} template (IoU {fit.iou:.2f} < "
                                f"{min_iou}): is it canonicalized?")
        raw = np.array([fit.pixels[n] for n in names])
        # Along the outline's normals: the template's corners are sharper than cloth.
        pixels, _ = snap_along_normals(raw, _image_normals(obs.camera, fit, names, height), mask,
                                       reach=max_off_cloth / m_per_px)
        points = obs.camera.pixel_to_table(pixels, obs.depth)
        score = fit.iou
    elif detector == "learned":
        model = model or KeypointModel.load(default_checkpoint(category), category=category)
        if model.category != category:
            raise CheckpointError(f"{model.path}: field 'category' is {model.category!r}, but {category!r} "
                                  "keypoints are needed")
        raw, conf = model.predict(obs.rgb, mask)
        score = float(conf.mean())
        if score < min_confidence:
            raise KeypointError(f"the detector is unsure (mean heatmap confidence {score:.2f} < {min_confidence})")
        pixels, _ = snap_to_mask(raw, mask)  # so the depth read is the cloth's, not the table's
        points = obs.camera.pixel_to_table(pixels, obs.depth)
    else:
        raise KeypointError(f"unknown detector {detector!r} (known: template, learned, truth)")
    limits = Plausibility(off_mask_px=max_off_cloth / m_per_px, max_residual=max_deviation)
    check_keypoints(names, points[:, :2], template.reference()[1], pixels=raw, mask=mask, limits=limits)
    h, w = obs.rgb.shape[:2]
    return {
        "category": category,
        "detector": detector,
        "score": float(score),
        "points": {n: [float(c) for c in pt] for n, pt in zip(names, points)},
        "pixels": {n: [float(c) for c in uv] for n, uv in zip(names, pixels)},
        "image_size": [int(w), int(h)],
        "time": float(obs.time),
    }


class DetectKeypointsParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    detector: Detector = Field("template", description="'template' (no training), 'learned' (checkpoint) or "
                                                         "'truth' (sim only)")
    category: str | None = Field(None, description="garment category; None: the simulator's (required on a "
                                                   "real robot)")
    checkpoint: str | None = Field(None, description="learned: the .pt file (default: the shipped "
                                                     "skills/checkpoints/keypoints_{category}.pt)")
    max_deviation: float = Field(0.2, gt=0, description="largest distance of one keypoint from where the "
                                                        "template puts it given the others, x garment size")
    max_off_cloth: float = Field(0.10, ge=0, description="farthest a detected keypoint may lie off the cloth (m)")
    min_iou: float = Field(0.6, ge=0, le=1, description="template: least IoU of the fitted outline with the mask")
    min_confidence: float = Field(0.1, ge=0, le=1, description="learned: least mean heatmap confidence")
    keypoints: str = Output("{keypoints}", description="written: {category, detector, score, points {name: "
                                                       "[x,y,z]}, pixels {name: [col,row]}, image_size, time}")


@register("detect_keypoints", params=DetectKeypointsParams)
class DetectKeypoints(FunnelsBehaviour):
    """Detect the garment's keypoints (template, learned or truth) and write them in the table frame."""

    def on_setup(self) -> None:
        p: DetectKeypointsParams = self.params  # type: ignore[assignment]
        self.models: dict[str, KeypointModel] = {}
        self.templates: dict[str, GarmentTemplate] = {}
        if p.category is not None:
            try:
                names_for(p.category)
                if p.detector == "learned":  # a bad checkpoint is a setup error: fail before anything moves
                    self.model_for(p.category)
            except (KeypointError, CheckpointError) as exc:
                raise RuntimeError(f"{self.source}: {exc}") from None

    def model_for(self, category: str) -> KeypointModel:
        if category not in self.models:
            path = resolve_checkpoint(self.params.checkpoint, category)  # type: ignore[attr-defined]
            self.models[category] = KeypointModel.load(path, category=category)
        return self.models[category]

    def template_for(self, category: str) -> GarmentTemplate:
        if category not in self.templates:
            self.templates[category] = GarmentTemplate(category)
        return self.templates[category]

    def on_update(self) -> Status:
        p: DetectKeypointsParams = self.params  # type: ignore[assignment]
        obs = self.backend.observe()
        try:
            category = p.category or str(require_truth(obs, "category", "detect_keypoints without 'category'"))
            result = detect_keypoints(
                obs, detector=p.detector, category=category,
                model=self.model_for(category) if p.detector == "learned" else None,
                template=self.template_for(category), max_deviation=p.max_deviation,
                max_off_cloth=p.max_off_cloth, min_iou=p.min_iou, min_confidence=p.min_confidence,
            )
        except (KeypointError, CheckpointError, PrivilegedStateMissing) as exc:
            raise SkillError(f"{p.detector} keypoints: {exc}") from None
        self.write("keypoints", result)
        names = list(result["points"])
        self.log.image("camera/rgb", obs.rgb)
        self.log.points2d("keypoints", np.array([result["pixels"][n] for n in names]), labels=names)
        self.log.points3d("world/keypoints", np.array([result["points"][n] for n in names]), labels=names,
                          radii=0.01)
        self.feedback_message = f"{len(names)} {category} keypoints ({p.detector}, score {result['score']:.2f})"
        return Status.SUCCESS


def _twin(name: str) -> str:
    """``left_x`` <-> ``right_x``; names on the axis are their own twin."""
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a):]
    return name


def _flipped(names: tuple[str, ...], points: np.ndarray, template: GarmentTemplate) -> bool:
    """Whether the true keypoints are all swapped left for right, as on a garment lying
    back side up (a funnel may land it so: the reward counts the mirror as canonical)."""
    try:
        check_keypoints(names, points[:, :2], template.reference()[1])
    except KeypointError as exc:
        return "swapped" in str(exc)
    return False


def _cloth_height(obs: Observation, mask: np.ndarray) -> float:
    """Median height of the cloth's top surface (m), from the depth image."""
    rows, cols = np.nonzero(mask)
    step = max(1, len(rows) // 2000)  # a sample is plenty for a median
    z = obs.camera.pixel_to_table(np.c_[cols[::step], rows[::step]], obs.depth)[:, 2]
    return float(np.clip(np.median(z), 0.0, 0.2))


def _image_normals(camera: CameraModel, fit: Any, names: tuple[str, ...], height: float) -> np.ndarray:
    """The fitted outline's outward normal at each keypoint, as unit image directions."""
    c, s = math.cos(fit.pose[2]), math.sin(fit.pose[2])
    local = np.array([fit.shape.keypoints[n] for n in names])
    normals = outward_normals(fit.shape.polygon, local) @ np.array([[c, s], [-s, c]])
    xy = np.array([fit.keypoints_xy[n] for n in names])
    z = np.full(len(xy), height)
    d = camera.table_to_pixel(np.c_[xy + 0.01 * normals, z]) - camera.table_to_pixel(np.c_[xy, z])
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def mark_keypoints(rgb: np.ndarray, pixels: dict[str, Any], colour: tuple[int, int, int] = (255, 230, 0), *,
                   radius: int = 5, filled: bool = True, labels: bool = True, font_scale: float = 0.4) -> np.ndarray:
    """``rgb`` with a dot per keypoint (``{name: (col, row)}``), labelled "L sleeve" etc.:
    the one drawing of keypoints that the fold table's and the benches' images share."""
    import cv2

    for name, (u, v) in pixels.items():
        at = (int(round(u)), int(round(v)))
        cv2.circle(rgb, at, radius, colour, -1 if filled else 2)
        if labels:
            label = name.replace("left_", "L ").replace("right_", "R ")
            cv2.putText(rgb, label, (at[0] + 6, at[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, font_scale,
                        (255, 255, 255), 1, cv2.LINE_AA)
    return rgb
