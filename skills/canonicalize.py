"""``canonicalize_align``: funnel the garment to its canonical shape at a target pose.

Each step observes, measures, stops if converged, else asks the policy for an action and
runs it as a Motion across ticks (so a timeout or Ctrl-C can pre-empt a fling mid-air).
SUCCESS when the ``until`` thresholds hold; FAILURE with the reason after ``max_steps``,
or when the backend refuses ``max_refusals`` actions in a row.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field, field_validator

from funnels.behaviours.behaviour import FunnelsBehaviour, SkillError
from funnels.behaviours.registry import Input, Output, register
from funnels.perception.metrics import iou
from funnels.robots.base import Action, Fling, MotionStatus, Observation, PickPlace, Pose2D
from funnels.skills.measure import goal_mask, measure, observed_mask
from funnels.skills.policies import PolicySpecError, check_policy, make_policy, policy_names


class Target(BaseModel):
    """A planar pose on the table (m, radians)."""

    model_config = ConfigDict(extra="forbid")
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.theta)


class Until(BaseModel):
    """Convergence thresholds; every one given must hold."""

    model_config = ConfigDict(extra="forbid")
    iou: float | None = Field(0.8, ge=0, le=1, description="mask IoU at least this")
    coverage: float | None = Field(None, ge=0, description="coverage at least this")
    r_ca: float | None = Field(None, ge=0, description="R_CA at most this (sim only)")


class CanonicalizeParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    target: Target = Input(Target(), description="goal pose of the garment on the table")
    until: Until = Input(Until(), description="when the garment counts as canonicalized")
    max_steps: int = Input(10, description="actions before giving up")
    policy: str | dict[str, Any] = Field("expert", description="'expert', 'coverage_fling' or "
                                                                "{value_maps: {checkpoint: FILE}}")
    primitives: Literal["both", "fling", "pick_place"] = Field("both", description="primitives the policy may use")
    max_refusals: int = Field(3, ge=1, description="refused actions in a row before FAILURE")
    fling_on_retry: bool = Field(True, description="when re-run after a failure (retry), start with a fling, "
                                 "even if the garment already meets 'until' (after a refused fling "
                                 "the policy may act otherwise first, e.g. drag the garment closer)")
    refling_after: int | None = Field(1, ge=1, description="steps without a better IoU after which the next "
                                      "action is a fling (corrections that stall or undo a fling's work); null: never")
    metrics: str = Output("{funnel}", description="written each step: iou, coverage, r_* (sim), steps, "
                                                  "attempt (1, 2, ... under a retry)")

    @field_validator("policy")
    @classmethod
    def _known_policy(cls, value: str | dict[str, Any]) -> str | dict[str, Any]:
        name = value if isinstance(value, str) else next(iter(value), None) if len(value) == 1 else None
        if name not in policy_names():
            raise ValueError(f"a policy name ({', '.join(policy_names())}) or {{name: {{options}}}}")
        try:
            check_policy(value)  # bad options at the tree's line, not when the run reaches the node
        except PolicySpecError as exc:
            raise ValueError(f"valid options ({exc})") from None
        return value


@register("canonicalize_align", params=CanonicalizeParams)
class CanonicalizeAlign(FunnelsBehaviour):
    """Canonicalize-align the garment at a target pose until converged (Cloth Funnels)."""

    def on_setup(self) -> None:
        try:
            self.policy = make_policy(self.params.policy)  # type: ignore[attr-defined]
        except PolicySpecError as exc:
            raise RuntimeError(f"{self.source}: {exc}") from None

    def on_initialise(self) -> None:
        p: CanonicalizeParams = self.params  # type: ignore[assignment]
        self.target = Target.model_validate(self.read("target")).pose()
        self.max_steps = int(self.read("max_steps"))
        self.primitives = ("fling", "pick_place") if p.primitives == "both" else (p.primitives,)
        self.runs = getattr(self, "runs", 0) + 1
        self.fresh_fling = p.fling_on_retry and self.runs > 1 and "fling" in self.primitives
        self.until = Until.model_validate(self.read("until"))
        self.steps = 0
        self.refused: list[Action] = []
        # A re-run right after one that ended on refusals starts on the cloth those actions
        # left as they found it: the policy is told them until an action runs (not counted
        # against max_refusals), or a retry's first fling repeats the last one refused (measured
        # on the folding table). Only while the cloth's mask is still the one they were refused on.
        self.inherited, self.inherited_mask = getattr(self, "ended_on_refusals", ([], None))
        self.ended_on_refusals: tuple[list[Action], np.ndarray | None] = ([], None)
        self.mask: np.ndarray | None = None  # the cloth as last measured
        self.motion: Any = None
        self.action: Action | None = None
        self.goal_cache: dict[int, np.ndarray] = {}
        self.best_iou = 0.0
        self.progress_step = 0  # the last step that beat the best IoU (or started a forced fling)
        self.history: list[dict[str, Any]] = []  # metrics before each step and after the last

    def on_update(self) -> Status:
        if self.motion is not None:
            status = self.motion.poll()
            if status is MotionStatus.RUNNING:
                self.feedback_message = f"step {self.steps + 1}: {type(self.action).__name__} running"
                return Status.RUNNING
            motion, self.motion = self.motion, None
            if status is MotionStatus.FAILURE:
                self.refused.append(self.action)  # type: ignore[arg-type]
                self.log.text("tree/log", f"{self.name}: action refused: {motion.reason}", level="WARN")
                if len(self.refused) >= self.params.max_refusals:  # type: ignore[attr-defined]
                    self.ended_on_refusals = (self.known_refused(), self.mask)
                    raise SkillError(f"the backend refused {len(self.refused)} actions in a row; last: {motion.reason}")
            else:
                self.refused.clear()
                self.inherited = []
                self.steps += 1
                if isinstance(self.action, Fling):
                    self.fresh_fling = False  # the retry's fling has changed the garment
        return self.step()

    def step(self) -> Status:
        obs = self.backend.observe()
        metrics = self.measure(obs)
        if self.inherited and not same_cloth(self.inherited_mask, self.mask):
            self.inherited = []  # something moved it since: the refusals say nothing about it now
        # A retry after a later node failed (keypoints not found on a converged garment)
        # must change the garment: its fresh fling comes before the convergence test.
        if self.converged(metrics) and not self.fresh_fling:
            self.feedback_message = f"converged after {self.steps} steps (IoU {metrics['iou']:.3f})"
            return Status.SUCCESS
        if self.steps >= self.max_steps:
            raise SkillError(f"not converged after {self.steps} steps (IoU {metrics['iou']:.3f}, "
                             f"best {self.best_iou:.3f})")
        try:
            primitives = ("fling",) if self.fling_next() else self.primitives
            self.action = self.policy.act(obs, self.target, primitives=primitives, refused=self.known_refused(),
                                          feasible=getattr(self.backend, "check", None))
        except ValueError as exc:
            raise SkillError(f"the {self.policy.name} policy found no action: {exc}") from None
        self.log_action(obs, self.action)
        self.motion = self.backend.start(self.action)
        self.feedback_message = f"step {self.steps + 1}: {type(self.action).__name__}"
        return Status.RUNNING

    def measure(self, obs: Observation) -> dict[str, Any]:
        size = obs.rgb.shape[0]
        if size not in self.goal_cache:
            try:
                self.goal_cache[size] = goal_mask(obs, self.target)
            except ValueError as exc:
                raise SkillError(str(exc)) from None
        mask = self.mask = observed_mask(obs)
        metrics = measure(obs, self.target, goal=self.goal_cache[size], mask=mask)
        if metrics["iou"] > self.best_iou + 0.01:
            self.progress_step = max(self.progress_step, self.steps)
        self.best_iou = max(self.best_iou, metrics["iou"])
        metrics.update(steps=self.steps, best_iou=self.best_iou, attempt=self.runs)  # runs: 1, 2, ... under a retry
        if len(self.history) > self.steps:  # re-measured after a refused action
            self.history.pop()
        self.history.append(dict(metrics))  # history[k]: the state after k actions
        self.write("metrics", {**metrics, "history": list(self.history)})
        self.log.image("camera/rgb", obs.rgb)
        self.log.mask("camera/mask", mask)
        self.log.mask("camera/goal", self.goal_cache[size])
        for key in ("iou", "coverage", "r_unf", "r_c", "r_a", "r_ca"):
            if key in metrics:
                self.log.scalar(f"metrics/{key}", float(metrics[key]))
        return metrics

    def fling_next(self) -> bool:
        """A retry starts with a fling; so does the step after ``refling_after`` steps that
        did not beat the best IoU by 0.01 (the expert's corrections can stall at IoU 0.6-0.7,
        or undo what a fling laid out, and a fresh fling from a spread garment recovers)."""
        if "fling" not in self.primitives:
            return False
        refused = self.known_refused()
        if self.fresh_fling and not (refused and isinstance(refused[-1], Fling)):
            # Until one runs; after a refused fling the policy may recentre first (with
            # flings only, every retry whose flings were out of reach ended on three refusals).
            return True
        after = self.params.refling_after  # type: ignore[attr-defined]
        if after is None or self.steps - self.progress_step < after:
            return False
        self.progress_step = self.steps + 1  # the fling's own result gets ``after`` steps too
        return True

    def known_refused(self) -> list[Action]:
        """The actions refused on the cloth as it lies now, oldest first."""
        return self.inherited + self.refused

    def converged(self, m: dict[str, Any]) -> bool:
        u = self.until
        checks = []
        if u.iou is not None:
            checks.append(m["iou"] >= u.iou)
        if u.coverage is not None:
            checks.append(m["coverage"] >= u.coverage)
        if u.r_ca is not None:
            if "r_ca" not in m:
                raise SkillError("until.r_ca needs the simulator's vertices; use iou/coverage on this backend")
            checks.append(m["r_ca"] <= u.r_ca)
        return bool(checks) and all(checks)

    def log_action(self, obs: Observation, action: Action) -> None:
        """The chosen action drawn on the camera image: grasp points and where they go."""
        if isinstance(action, Fling):
            grasps = np.array([action.left, action.right])
            uv = obs.camera.table_to_pixel(grasps)
            d = np.array(action.direction) * 0.15
            tip = obs.camera.table_to_pixel(np.c_[grasps[:, :2] + d, grasps[:, 2]])
            self.log.arrows2d("policy/action", uv, tip - uv, labels=["fling L", "fling R"])
        elif isinstance(action, PickPlace):
            uv = obs.camera.table_to_pixel(np.array([action.pick, action.place]))
            self.log.arrows2d("policy/action", uv[:1], uv[1:] - uv[:1], labels=["pick&place"])

    def on_terminate(self, new_status: Status) -> None:
        if self.motion is not None and new_status == Status.INVALID:
            self.motion.cancel()  # pre-empted mid-motion: release and stop
            self.motion = None


def same_cloth(before: np.ndarray | None, now: np.ndarray | None, min_iou: float = 0.98) -> bool:
    """Whether two cloth masks show the cloth where it was (a refused action leaves it so)."""
    if before is None or now is None or before.shape != now.shape or not (before.any() or now.any()):
        return False
    return iou(before, now) >= min_iou
