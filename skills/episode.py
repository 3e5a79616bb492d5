"""Episode bookkeeping: set up a garment state, and measure a downstream result.

- ``reset_garment``: a task from a task file (``funnels tasks generate``), or one the
  backend generates from the run's seed; on a real robot the backend asks the operator.
- ``measure_fold``: fold success as the paper defines it, R_unf against the ground-truth
  folded configuration (the same heuristic applied, in the simulator, to the canonical
  garment at the target pose), under a threshold. Sim only: elsewhere it says so.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import partial
from typing import Any, Literal

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from funnels.behaviours.behaviour import FunnelsBehaviour, SkillError
from funnels.behaviours.registry import REGISTRY, Input, Output, register
from funnels.perception.goal import canonical_from_goal
from funnels.perception.reward import canonical_scale, halves_gap, mirrored_goal, rewards
from funnels.robots.base import Pose2D
from funnels.skills.canonicalize import Target
from funnels.skills.fold import FOLD_SEQUENCES, FOLD_SPEED, places_on_cloth

FOLD_SUCCESS_THRESHOLD = 0.15
"""R_unf (normalised by sqrt(h*w)) under which a fold counts as a success. Chosen from
pictures (docs/img/fold_threshold.png, made by bench/fold_table.py): on 12 hard shirts the
folds that look folded scored 0.074-0.111, the nearest that do not (a fold that blew up
half way, sleeves left out) 0.251-0.266. The sim's own noise is of that size: the same two
folds from one start, run after different histories in a process, ended R_unf 0.12-0.18
apart (docs/sim.md), so a paper-like 0.10 would fail good folds by noise alone."""

PANTS_FOLD_SUCCESS = (0.20, 0.18)
"""Pants: (R_unf, halves' gap) both at or under which a fold counts as a success. R_unf
alone cannot tell a pants fold from a ring (one leg drawn beside the other): on 8 unseen
hard pants (session 34, docs/img/pants_fold_gap.png) the two rings scored R_unf 0.104 and
0.116, the two folds 0.088 and 0.178. The halves' gap tells them apart: the folds 0.140
and 0.153, the rings 0.211 and 0.239, a fold that barely moved 0.291; the tasks' own
reference folds 0.124-0.160, the flat pants 0.36-0.42. So the gap decides (0.18, over
every reference and under every ring), and R_unf 0.2 (the shirts' 0.15 failed one of
the two folds) only asks for the reference's compact shape. Five folds: provisional."""


REFERENCE_LIFT = 0.12
"""The reference fold's lift: the fold skills' default (FoldParams.lift)."""
REFERENCE_SPEED = FOLD_SPEED
"""The reference fold's speed while holding the cloth: the fold skills' default."""


def reference_key(garment: str, lift: float, speed: float = REFERENCE_SPEED) -> tuple:
    """The cache key of a reference fold (the prefetch, the stored files and the measure
    must all name it alike)."""
    return (garment, lift, speed)


def reference_fold(backend: Any, target: Pose2D, garment: str = "shirt", lift: float = REFERENCE_LIFT,
                   speed: float = REFERENCE_SPEED) -> np.ndarray:
    """The ground-truth folded configuration: ``garment``'s fold sequence applied, by the
    simulator, to the canonical garment at ``target`` (kept per process, see
    :func:`funnels.robots.sim.reference.reference_configuration`).

    pybullet blows up on some four-layer folds (docs/sim.md); a blow-up says nothing about
    the fold, so the reference is redone with another lift.
    """
    # Each fold as its tree node does at its defaults (the picks are on the truth's cloth).
    folds = [(skill.plan_from, REGISTRY.get(name).params.model_fields["place_on_cloth"].default)
             for name, skill in FOLD_SEQUENCES[garment]]
    errors = []
    # One cache key for the requested lift, retries included: the next call for the same
    # fold must find the reference this one settled on.
    for attempt in (lift, lift * 1.4, lift * 0.75):
        def step(o: Any, i: int, attempt: float = attempt) -> Any:
            if i >= len(folds):
                return None
            plan, on_cloth = folds[i]
            action = replace(plan(o.truth["keypoints"], attempt), speed=speed)
            return places_on_cloth(action, o) if on_cloth else action

        try:
            return backend.reference_configuration(target, step, key=reference_key(garment, lift, speed))
        except RuntimeError as exc:
            errors.append(f"lift {attempt:.2f}: {exc}")
    raise SkillError("the reference fold failed: " + "; ".join(errors))


class ResetParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    tasks: str | None = Input(None, description="task file (.npz from `funnels tasks generate`); none: generate")
    index: int = Input(0, description="which task of the file")


@register("reset_garment", params=ResetParams)
class ResetGarment(FunnelsBehaviour):
    """Set up the garment: a stored task, or one generated from the run's seed."""

    def on_update(self) -> Status:
        path = self.read("tasks")
        if path is None:
            self.backend.reset()
        else:
            loader = getattr(self.backend, "load_task", None)
            if loader is None:
                raise SkillError(f"backend '{self.backend.name}' cannot load task files")
            try:
                task = loader(path, int(self.read("index")))
            except (OSError, ValueError, IndexError, KeyError) as exc:
                raise SkillError(f"cannot load task {self.read('index')} of {path}: {exc}") from None
            self.backend.reset(task)
        obs = self.backend.observe()
        self.log.image("camera/rgb", obs.rgb)
        return Status.SUCCESS


def fold_thresholds(garment: str, threshold: float | None = None,
                    halves_threshold: float | None = None) -> tuple[float, float | None]:
    """(R_unf threshold, halves' gap threshold or None) of a fold of ``garment``: the
    given ones, else the garment's (:data:`FOLD_SUCCESS_THRESHOLD`, :data:`PANTS_FOLD_SUCCESS`)."""
    r_unf, gap = PANTS_FOLD_SUCCESS if garment == "pants" else (FOLD_SUCCESS_THRESHOLD, None)
    return (r_unf if threshold is None else threshold), (gap if halves_threshold is None else halves_threshold)


def fold_succeeded(r_unf: float, gap: float, threshold: float, halves_threshold: float | None) -> bool:
    """R_unf at or under ``threshold`` and, where there is one, the halves' gap at or under
    ``halves_threshold`` (NaN: never)."""
    return r_unf <= threshold and (halves_threshold is None or gap <= halves_threshold)


class MeasureFoldParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    target: Target = Input(Target(), description="the pose the garment was funnelled to")
    garment: Literal["shirt", "pants"] = Field("shirt", description="which fold sequence was applied")
    threshold: float | None = Field(None, gt=0, description="R_unf under which the fold succeeded (default: the "
                                    "garment's: shirt 0.15, pants 0.2)")
    halves_threshold: float | None = Field(None, gt=0, description="halves' gap under which the fold succeeded "
                                           "(default: the garment's: pants 0.18; shirts are not judged by it)")
    lift: float = Field(REFERENCE_LIFT, gt=0, description="lift of the reference fold (as the fold skills')")
    speed: float = Field(REFERENCE_SPEED, gt=0, le=1.0, description="speed of the reference fold while holding the "
                         "cloth (as the fold skills')")
    flipped_reference: bool = Field(True, description="a fold that lies flipped over is measured against the "
                                                      "reference fold turned over (false: its mirror only)")
    result: str = Output("{fold}", description="{success, r_unf, r_ca, halves_gap, threshold, halves_threshold, "
                                                 "flipped}")


@register("measure_fold", params=MeasureFoldParams)
class MeasureFold(FunnelsBehaviour):
    """Fold success: R_unf against the simulator's reference fold under a threshold (pants: and the halves' gap).

    A garment the funnel left flipped over (back side up: the reward takes it as
    canonical) folds with its layers stacked the other way round, which the mirror alone
    does not match (docs/sim.md: +0.01 R_unf). So a fold that lies flipped (the
    reference's mirror fits it better than the reference itself) is measured against the
    reference turned over (``turn_index``: the mesh is symmetric, so the flipped
    garment's fold is the front-up fold relabelled, up to the sim's noise).

    On a backend that can (the sim), the reference fold is computed in a second process
    as soon as the garment is reset, so it is ready, or nearly, when the fold ends.
    """

    def on_setup(self) -> None:
        if hasattr(self.backend, "on_reset") and hasattr(self.backend, "prefetch_reference"):
            self.backend.on_reset(self._prefetch)

    def _prefetch(self) -> None:
        p: MeasureFoldParams = self.params  # type: ignore[assignment]
        try:  # the keys are reference_fold's own cache keys
            target = Target.model_validate(self.read("target")).pose()
            self.backend.prefetch_reference(target, [reference_key(p.garment, p.lift, p.speed)],
                                            partial(reference_fold, target=target, garment=p.garment, lift=p.lift,
                                                    speed=p.speed))
        except Exception:  # noqa: BLE001 - a speed-up only (target not known yet, no child): measured in place
            return

    def on_update(self) -> Status:
        p: MeasureFoldParams = self.params  # type: ignore[assignment]
        reference_fn = getattr(self.backend, "reference_configuration", None)
        obs = self.backend.observe()
        truth = obs.truth or {}
        if reference_fn is None or "vertices" not in truth:
            raise SkillError("fold success needs the simulator's reference fold; this backend has none")
        target = Target.model_validate(self.read("target")).pose()
        reference = reference_fold(self.backend, target, p.garment, p.lift, p.speed)
        canonical = canonical_from_goal(truth["goal_vertices"], Pose2D(*truth["goal_pose"]))
        scale = canonical_scale(canonical)
        verts = np.asarray(truth["vertices"])
        mirror_index = truth.get("mirror_index")

        def unfolded(ref: np.ndarray) -> tuple[float, float]:  # R_unf as it is, and of the mirror
            return tuple(float(np.linalg.norm(verts[:, :2] - c[:, :2], axis=1).mean()) / scale
                         for c in (ref, mirrored_goal(ref, mirror_index=mirror_index)))

        # Which way up the garment lies, by the reference's mirror fitting better; then
        # the mirror counts as well as the reference itself.
        as_is, mirrored = unfolded(reference)
        flipped = mirrored < as_is
        turn_index = truth.get("turn_index")
        if flipped and p.flipped_reference and turn_index is not None:
            reference = reference[np.asarray(turn_index)]
            as_is, mirrored = unfolded(reference)
        r_unf = min(as_is, mirrored)
        # The paper also reports success by R_CA (the fold's shape after the best rigid fit).
        r_ca = float(rewards(verts, reference, canonical=canonical, mirror_index=mirror_index).r_ca)
        # Near zero when one half lies on the other: what tells a pants fold from a ring.
        gap = halves_gap(verts, mirror_index, scale) if mirror_index is not None else math.nan
        threshold, halves_threshold = fold_thresholds(p.garment, p.threshold, p.halves_threshold)
        success = fold_succeeded(r_unf, gap, threshold, halves_threshold)
        self.write("result", {"success": bool(success), "r_unf": r_unf, "r_ca": r_ca, "halves_gap": gap,
                              "threshold": threshold, "halves_threshold": halves_threshold,
                              "flipped": bool(flipped)})
        self.log.image("camera/rgb", obs.rgb)  # the folded garment, as measured
        self.log.scalar("metrics/fold_r_unf", r_unf)
        self.log.scalar("metrics/fold_r_ca", r_ca)
        if gap == gap:  # NaN: the backend gives no mirror correspondence
            self.log.scalar("metrics/fold_halves_gap", gap)
        judged = f", halves' gap {gap:.3f} (threshold {halves_threshold})" if halves_threshold is not None else ""
        self.feedback_message = (f"fold {'succeeded' if success else 'failed'}: R_unf {r_unf:.3f} "
                                 f"(threshold {threshold}){judged}, R_CA {r_ca:.3f}")
        return Status.SUCCESS
