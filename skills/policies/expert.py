"""A privileged expert funnel policy for the simulator.

It reads the true vertices (``Observation.truth``) and knows which vertex of the garment
belongs where in the goal, so it can do what the learned policy has to infer from pixels:

- **Aligned-Fling** while the garment is crumpled (coverage below
  ``pick_place_above_coverage``) or far from the target (IoU below ``fling_below_iou``):
  grasp the two visible vertices, at least ``min_grasp_separation`` apart, whose canonical
  positions are nearest the garment's top corners (shoulders, or waist corners for pants
  and skirts), fling them to the target's shoulder width, and lay the garment down along
  the target's heading with the grasp line released ``release_offset`` short of the goal
  line (the cloth slides on after release). A flipped grasp lands the garment mirrored,
  which the symmetric reward counts as canonical.
- **Pick&place corrections** when close: shape first (the visible vertex farthest from
  the best-aligned goal, moved to where that goal has it), then pose (a two-arm drag of
  the whole garment onto the target). Corrections smaller than ``min_correction`` are not
  worth the disturbance a grasp causes, so the expert flings instead when nothing larger
  is left.
- **Staying feasible**: given the backend's dry run (``feasible``), the expert tries its
  fling candidates in order (grasps moved inwards, then farther apart) and takes the first
  the arms can do; when none can (the garment lies out of reach), or when the backend
  refuses a fling, one pick&place drags the garment towards the target first.

On a backend without privileged state it fails with a clear message.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from funnels.perception.goal import canonical_from_goal, goal_vertices, rasterize_mask
from funnels.perception.metrics import coverage, iou
from funnels.perception.reward import mirrored_goal, rewards
from funnels.robots.base import Action, DualPickPlace, Fling, Observation, PickPlace, Pose2D, require_truth

GRASP_PAIRS = (("left_shoulder", "right_shoulder"), ("left_waist", "right_waist"))


class ExpertPolicy:
    """The sim expert (see the module docstring).

    Args:
        pick_place_above: mask IoU above which corrections replace flings ("both" mode).
        pick_place_above_coverage: coverage above which the garment counts as laid out
            (a fling in this sim leaves 0.85-0.9, a crumpled shirt 0.5-0.65): corrections...
        fling_below_iou: ... unless the IoU is below this (the garment lies far from the
            target: only a fling moves it there whole).
        release_offset: metres before the goal's grasp line at which a fling releases.
        min_correction: smallest vertex misfit (m) a pick&place is spent on.
        lift: pick&place lift height (m); low, so the cloth does not tent and refold.
        fling_height: grasp height at the top of a fling (m).
        visible_tolerance: a vertex is visible when the depth image sees it within this (m).
        max_drag: the longest recentring drag when a fling is out of reach (m).
        min_grasp_separation: fling grasps closer than this on the table would put the
            two grippers into each other (m).
        min_pose_correction: the largest vertex displacement (m) of the best-aligned goal
            from the target worth a two-arm drag.
        shape_first_above: shape misfits (m) above this (and above the pose error) are
            fixed before the pose.
        drag_lift: lift of the two-arm drag (m): low, so the garment slides, not folds.
        wider_grasps: the further grasp separations (m) tried when a fling is infeasible.
        max_correction_checks: dry runs spent on finding a feasible correction.
        refused_radius: a pick&place is not offered with its pick this close (m) to one
            refused since the last action that ran: the cloth is back where that action
            found it, and a neighbouring vertex dragged to its neighbouring goal fails the
            same way.
    """

    name = "expert"

    def __init__(
        self,
        *,
        pick_place_above: float = 0.75,
        pick_place_above_coverage: float = 0.65,
        fling_below_iou: float = 0.5,
        release_offset: float = 0.15,
        min_correction: float = 0.03,
        lift: float = 0.10,
        fling_height: float = 0.7,
        visible_tolerance: float = 0.012,
        max_drag: float = 0.35,
        min_grasp_separation: float = 0.15,
        min_pose_correction: float = 0.05,
        shape_first_above: float = 0.06,
        drag_lift: float = 0.06,
        wider_grasps: Sequence[float] = (0.25, 0.35),
        max_correction_checks: int = 6,
        refused_radius: float = 0.05,
    ) -> None:
        self.pick_place_above = pick_place_above
        self.pick_place_above_coverage = pick_place_above_coverage
        self.fling_below_iou = fling_below_iou
        self.release_offset = release_offset
        self.min_correction = min_correction
        self.lift = lift
        self.fling_height = fling_height
        self.visible_tolerance = visible_tolerance
        self.max_drag = max_drag
        self.min_grasp_separation = min_grasp_separation
        self.min_pose_correction = min_pose_correction
        self.shape_first_above = shape_first_above
        self.drag_lift = drag_lift
        self.candidate_separations = (min_grasp_separation, *wider_grasps)
        self.max_correction_checks = max_correction_checks
        self.refused_radius = refused_radius
        self.last_info: dict[str, Any] = {}

    def act(self, obs: Observation, target: Pose2D, *, primitives: Sequence[str] = ("fling", "pick_place"),
            refused: Sequence[Action] = (), feasible: Callable[[Action], str | None] | None = None) -> Action:
        """The next action. ``feasible``: the backend's dry run (why an action would be
        refused, or None), used to pick a fling the arms can do."""
        verts = np.asarray(require_truth(obs, "vertices", "the expert policy"), dtype=np.float64)
        goal_now = require_truth(obs, "goal_vertices", "the expert policy")
        goal_pose = Pose2D(*require_truth(obs, "goal_pose", "the expert policy"))
        canonical = canonical_from_goal(goal_now, goal_pose)
        goal = goal_vertices(canonical, target)
        visible = self.visible(obs, verts)
        if not visible.any():
            raise ValueError("no cloth vertex is visible to the camera")
        goal_mask = rasterize_mask(obs.camera, goal, obs.truth["triangles"])
        mask_iou = iou(obs.truth["mask"], goal_mask)
        # Fling a crumpled or far-off garment; once a fling has laid it out near the target
        # (coverage and IoU fair), what is left is local (a drooping sleeve, a folded
        # corner, a few cm of pose): pick&place.
        cover = coverage(obs.truth["mask"], goal_mask)
        far = (cover < self.pick_place_above_coverage or mask_iou < self.fling_below_iou) \
            and mask_iou < self.pick_place_above
        use_fling = "fling" in primitives and ("pick_place" not in primitives or far)
        why = None
        if not use_fling:
            # With flings allowed, a correction the dry run never passed is not offered: three
            # refusals in a row end the funnel, a fling does not.
            action, passed_over = self.correction(verts, goal, canonical, obs, visible, refused, feasible,
                                                  offer_unchecked="fling" not in primitives)
            if action is not None:
                self.last_info = {"primitive": "pick_place", "iou": mask_iou}
                return action
            if "fling" not in primitives:
                raise ValueError("no correction left above min_correction and flinging is not allowed")
            if passed_over:
                why = "no feasible correction"
        if refused and isinstance(refused[-1], Fling) and "pick_place" in primitives and len(refused) == 1:
            # The fling was out of reach: drag the garment towards the target first.
            self.last_info = {"primitive": "pick_place", "iou": mask_iou, "why": "recentre"}
            return self.recentre(verts, target, visible)
        self.last_info = {"primitive": "fling", "iou": mask_iou}
        if why is not None:
            self.last_info["why"] = why
        if feasible is None:
            return self.aligned_fling(verts, canonical, target, obs, visible, len(refused))
        tried = []
        for fling in self.fling_candidates(verts, canonical, target, obs, visible, len(refused)):
            reason = feasible(fling)
            if reason is None:
                return fling
            tried.append(fling)
        if not tried:  # no candidate at all: the first one's own error says why
            return self.aligned_fling(verts, canonical, target, obs, visible, len(refused))
        if "pick_place" in primitives:  # every fling out of reach: bring the garment closer
            self.last_info = {"primitive": "pick_place", "iou": mask_iou, "why": "recentre"}
            return self.recentre(verts, target, visible)
        return tried[0]  # the backend refuses it, with its reason

    # ----------------------------------------------------------------- primitives
    def fling_candidates(self, verts: np.ndarray, canonical: np.ndarray, target: Pose2D, obs: Observation,
                         visible: np.ndarray, attempt: int) -> Iterator[Fling]:
        """Aligned flings in order of preference, each with other grasps: moved inwards
        (an arm at the edge of its reach), then farther apart on the table (two arms that
        would come too close)."""
        seen = set()
        for separation in self.candidate_separations:
            for extra in range(3):
                try:
                    fling = self.aligned_fling(verts, canonical, target, obs, visible, attempt + extra,
                                               separation=separation)
                except ValueError:
                    continue
                if (fling.left, fling.right) not in seen:
                    seen.add((fling.left, fling.right))
                    yield fling

    def aligned_fling(self, verts: np.ndarray, canonical: np.ndarray, target: Pose2D, obs: Observation,
                      visible: np.ndarray, attempt: int, separation: float | None = None) -> Fling:
        ids = obs.truth.get("keypoint_ids", {})
        pair = next((p for p in GRASP_PAIRS if p[0] in ids and p[1] in ids), None)
        if pair is None:
            raise ValueError(f"the garment has no grasp keypoints (needs one of {GRASP_PAIRS})")
        anchors = canonical[[ids[pair[0]], ids[pair[1]]], :2]
        # A refused fling (reach, clearance) retries with grasps moved inwards.
        inward = min(0.04 * attempt, 0.4 * float(np.linalg.norm(anchors[1] - anchors[0])))
        anchors = _inwards(anchors, inward)
        grasps = self.grasp_pair(verts, canonical, anchors, np.flatnonzero(visible), separation)
        # The left arm stands at -x: give it the grasp nearer its side, or the arms would
        # cross. Which shoulder lands where then follows; a mirrored landing is canonical.
        if verts[grasps[0], 0] > verts[grasps[1], 0]:
            grasps.reverse()
        goal_line = target.apply(np.c_[anchors, np.zeros(2)])[:, :2]
        width = float(np.linalg.norm(goal_line[1] - goal_line[0]))
        # The body hangs below the grasp line: in the goal frame it extends towards -y.
        direction = (math.sin(target.theta), -math.cos(target.theta))
        place = goal_line.mean(0) + np.array(direction) * self.release_offset
        return Fling(
            left=tuple(float(c) for c in verts[grasps[0]]),
            right=tuple(float(c) for c in verts[grasps[1]]),
            height=self.fling_height,
            direction=direction,
            place=(float(place[0]), float(place[1])),
            width=width,
        )

    def grasp_pair(self, verts: np.ndarray, canonical: np.ndarray, anchors: np.ndarray,
                   candidates: np.ndarray, separation: float | None = None) -> list[int]:
        """The visible pair nearest (in the canonical garment) to the two anchors that lies
        at least ``separation`` (default ``min_grasp_separation``) apart on the table: on a
        crumpled shirt the shoulders often lie together, and two grippers that close collide."""
        separation = self.min_grasp_separation if separation is None else separation
        near = []
        for anchor in anchors:
            d = np.linalg.norm(canonical[candidates, :2] - anchor, axis=1)
            order = np.argsort(d)[:40]
            near.append((candidates[order], d[order]))
        (ia, da), (ib, db) = near
        apart = np.linalg.norm(verts[ia, None, :2] - verts[None, ib, :2], axis=2)
        cost = da[:, None] + db[None, :]
        cost[(apart < separation) | (ia[:, None] == ib[None, :])] = np.inf
        if not np.isfinite(cost).any():
            raise ValueError(f"no two visible grasp points near the garment's top corners lie "
                             f"{separation * 100:.0f} cm apart")
        a, b = np.unravel_index(np.argmin(cost), cost.shape)
        return [int(ia[a]), int(ib[b])]

    def correction(self, verts: np.ndarray, goal: np.ndarray, canonical: np.ndarray, obs: Observation,
                   visible: np.ndarray, refused: Sequence[Action],
                   feasible: Callable[[Action], str | None] | None = None,
                   offer_unchecked: bool = True) -> tuple[Action | None, bool]:
        """Shape first, then pose: a pick&place that moves the worst-placed visible vertex to
        where the best-aligned goal has it (fixing a sleeve does not drag the garment
        towards the target, which a single grasp cannot do without deforming it); once the
        shape is right, a two-arm drag that slides the whole garment onto the target.
        With ``feasible``, candidates the arms cannot do are passed over (a few checks at most);
        once the checks are spent, the next candidate is offered unchecked (the backend says
        why if it must) or, without ``offer_unchecked``, there is no correction (None).
        Returns the correction (or None) and whether the dry run (or its budget) ruled out
        a candidate."""
        checks = [self.max_correction_checks]
        passed_over = [False]

        def ok(action: Action | None) -> bool:
            if action is None or feasible is None:
                return action is not None
            if checks[0] <= 0:
                passed_over[0] = not offer_unchecked
                return offer_unchecked
            checks[0] -= 1
            passed = feasible(action) is None
            passed_over[0] |= not passed
            return passed

        drags: list[DualPickPlace | None] = []

        def drag() -> DualPickPlace | None:
            if not drags:  # once: the pose branch and the last resort ask for the same drag
                for extra in range(3 if feasible is not None else 1):  # grasps further inwards
                    action = self.rigid_drag(verts, goal, canonical, obs, visible, refused, extra)
                    if action is None or ok(action):
                        break
                    action = None
                drags.append(action)
            return drags[0]

        mirror_index = obs.truth.get("mirror_index")
        fit = rewards(verts, goal, canonical=canonical, mirror_index=mirror_index)
        if fit.mirrored:
            goal = mirrored_goal(goal, mirror_index=mirror_index)
        aligned = fit.transform.apply(goal[:, :2])
        shape = np.linalg.norm(verts[:, :2] - aligned, axis=1)
        shape[~visible] = -1.0
        pose = float(np.linalg.norm(aligned - goal[:, :2], axis=1).max())
        refused_picks = np.array([a.pick for a in refused if isinstance(a, PickPlace)]).reshape(-1, 3)
        if pose >= self.min_pose_correction and (shape.max() < max(self.shape_first_above, pose)
                                                 or any(isinstance(a, PickPlace) for a in refused)):
            action = drag()
            if action is not None:
                return action, passed_over[0]
        for i in np.argsort(-shape)[:20]:
            if shape[i] < self.min_correction:
                break
            pick = tuple(float(c) for c in verts[i])
            if len(refused_picks) and np.linalg.norm(refused_picks - pick, axis=1).min() < self.refused_radius:
                continue
            action = PickPlace(pick=pick, place=(float(aligned[i, 0]), float(aligned[i, 1]), 0.0), lift=self.lift)
            if ok(action):
                return action, passed_over[0]
        action = drag() if pose >= self.min_pose_correction else None
        return action, passed_over[0]

    def rigid_drag(self, verts: np.ndarray, goal: np.ndarray, canonical: np.ndarray, obs: Observation,
                   visible: np.ndarray, refused: Sequence[Action], extra: int = 0) -> DualPickPlace | None:
        """Both arms grasp the garment near its top corners and slide it onto the goal
        (grasps moved inwards after each refused drag, and ``extra`` steps more)."""
        if sum(isinstance(a, DualPickPlace) for a in refused) >= 2:
            return None
        ids = obs.truth.get("keypoint_ids", {})
        pair = next((p for p in GRASP_PAIRS if p[0] in ids and p[1] in ids), None)
        if pair is None:
            return None
        anchors = canonical[[ids[pair[0]], ids[pair[1]]], :2]
        inward = 0.05 * (1 + extra + sum(isinstance(a, DualPickPlace) for a in refused))
        anchors = _inwards(anchors, inward)
        try:
            i, j = self.grasp_pair(verts, canonical, anchors, np.flatnonzero(visible))
        except ValueError:
            return None
        if verts[i, 0] > verts[j, 0]:
            i, j = j, i
        move = lambda k: (tuple(float(c) for c in verts[k]), (float(goal[k, 0]), float(goal[k, 1]), 0.0))  # noqa: E731
        return DualPickPlace(left=move(i), right=move(j), lift=self.drag_lift)

    def recentre(self, verts: np.ndarray, target: Pose2D, visible: np.ndarray) -> PickPlace:
        """Pick the visible vertex nearest the arms' shared workspace (the table centre) and
        drag it so the garment's centre moves up to ``max_drag`` towards the target."""
        candidates = np.flatnonzero(visible)
        i = int(candidates[np.linalg.norm(verts[candidates, :2], axis=1).argmin()])
        shift = np.array([target.x, target.y]) - verts[:, :2].mean(0)
        norm = float(np.linalg.norm(shift))
        if norm > self.max_drag:
            shift *= self.max_drag / norm
        place = verts[i, :2] + shift
        return PickPlace(pick=tuple(float(c) for c in verts[i]), place=(float(place[0]), float(place[1]), 0.0),
                         lift=self.lift)

    # ----------------------------------------------------------------- perception
    def visible(self, obs: Observation, verts: np.ndarray) -> np.ndarray:
        """Vertices the camera sees (not under another layer): depth agrees at their pixel."""
        uv = obs.camera.table_to_pixel(verts)
        cols = np.clip(np.round(uv[:, 0]).astype(int), 0, obs.camera.width - 1)
        rows = np.clip(np.round(uv[:, 1]).astype(int), 0, obs.camera.height - 1)
        cam_z = obs.camera.pose[2, 3]
        seen = obs.depth[rows, cols]
        return np.abs(seen - (cam_z - verts[:, 2])) < self.visible_tolerance


def _inwards(anchors: np.ndarray, distance: float) -> np.ndarray:
    """Both anchors moved ``distance`` towards their midpoint."""
    centre = anchors.mean(0)
    return anchors + (centre - anchors) / np.linalg.norm(centre - anchors, axis=1, keepdims=True) * distance
