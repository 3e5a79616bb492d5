"""How close a garment is to its goal: the paper's metrics from one observation.

Image metrics (IoU and coverage of the cloth mask seen in the RGB image against the goal
mask) work on any backend that can give a goal mask; the vertex metrics (R_unf, R_C, R_A,
R_CA) need the simulator's privileged vertices and are left out elsewhere.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from funnels.perception.goal import canonical_from_goal, goal_vertices, rasterize_mask
from funnels.perception.masks import cloth_mask
from funnels.perception.metrics import coverage, iou
from funnels.perception.reward import PAPER_ALPHA, PAPER_TAU, rewards
from funnels.robots.base import Observation, Pose2D


def goal_mask(obs: Observation, target: Pose2D) -> np.ndarray:
    """The canonical garment's mask at ``target`` (from the sim's truth)."""
    truth = obs.truth or {}
    if "goal_vertices" not in truth:
        raise ValueError("this backend gives no goal shape; image metrics need the garment's canonical template")
    canonical = canonical_from_goal(truth["goal_vertices"], Pose2D(*truth["goal_pose"]))
    return rasterize_mask(obs.camera, goal_vertices(canonical, target), truth["triangles"])


def observed_mask(obs: Observation) -> np.ndarray:
    """The cloth mask from the RGB image alone, as a real robot sees it (the sim says which
    colours are table and board, which a robot's config would)."""
    truth = obs.truth or {}
    return cloth_mask(obs.rgb, table_color=truth.get("table_rgb"), also_background=truth.get("background_rgb", ()))


def measure(obs: Observation, target: Pose2D, *, alpha: float = PAPER_ALPHA, tau: float = PAPER_TAU,
            goal: np.ndarray | None = None, mask: np.ndarray | None = None) -> dict[str, Any]:
    """IoU, coverage (from the camera's mask), and R_unf/R_C/R_A/R_CA when truth exists."""
    mask = observed_mask(obs) if mask is None else mask
    gm = goal if goal is not None else goal_mask(obs, target)
    out: dict[str, Any] = {"iou": float(iou(mask, gm)), "coverage": float(coverage(mask, gm))}
    truth = obs.truth or {}
    if "vertices" in truth and "goal_vertices" in truth:
        canonical = canonical_from_goal(truth["goal_vertices"], Pose2D(*truth["goal_pose"]))
        r = rewards(truth["vertices"], goal_vertices(canonical, target), canonical=canonical,
                    mirror_index=truth.get("mirror_index"), alpha=alpha, tau=tau)
        out.update(r_unf=float(r.r_unf), r_c=float(r.r_c), r_a=float(r.r_a), r_ca=float(r.r_ca),
                   mirrored=bool(r.mirrored))
    return out
