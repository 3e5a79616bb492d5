"""Self-supervised training of the funnel value-map policy in the simulator (``funnels train funnel``).

The loop is the paper's (Cloth Funnels, "Policy" and "Loss" in shared/REFERENCE.md):

1. **Collect.** Sim workers run episodes of ``steps_per_episode`` actions on generated
   (or file) tasks. Each action is chosen epsilon-greedily in two independent draws:
   with probability ``eps_primitive`` the primitive is uniform among those with a valid
   pixel (else the best primitive), and with probability ``eps_params`` the action
   parameters (view and pixel) are uniform over that primitive's valid, reachable pixels
   (else its argmax). Each epsilon is ``start * 0.5 ** (policy_steps / half_life)``,
   half-lives 5000 (primitive) and 2500 (parameters) as in the paper; the public
   implementation's 10000 / 5000 is one config change.
2. **Label.** The rewards come from the simulator's true vertices before and after the
   action; the targets are the delta rewards ``(dR_C, dR_A)`` divided by 0.072
   (:func:`funnels.perception.reward.delta_rewards`); gamma = 0, no bootstrapping.
3. **Store.** The view the action was chosen in, the primitive, the pixel and the two
   targets go to an on-disk replay buffer (:mod:`funnels.skills.policies.replay`).
4. **Learn.** Adam on the loss at the chosen pixel only, both terms of the chosen
   primitive (:func:`~funnels.skills.policies.value_maps.value_loss`; MSE and lr 1e-4
   as in the paper, smooth-L1 and 1e-3 as in the public implementation by config),
   BatchNorm in train mode, ``updates_per_step`` updates per collected transition. The
   workers get the new weights with their next episode.

**Warm start from the expert** (optional, ``warm_start.episodes``): the first episodes
are acted by the privileged sim expert (:class:`~funnels.skills.policies.expert.ExpertPolicy`).
Its Fling/PickPlace is mapped back to the *nearest policy action*: the view and pixel
whose decoded grasp points (fling: both grasps; pick&place: pick and place) land closest,
in view pixels, to the expert's, among valid pixels, with the fling's swing direction on
the same side. The target on that pixel is the measured delta reward of an action:

* ``execute: mapped`` (default): the nearest policy action is what runs, so the target
  is exactly that pixel's value (the expert only chooses *which* pixel), consistent
  with every other transition in the buffer. The expert's flings grasp the garment's
  top corners and swing away from its top, which the policy's fling (always towards
  the view's up, left grasp on the left arm's side) cannot express: mapped as they are
  they land the garment upside down (measured: mask IoU to 0.0-0.1). So a fling is
  first re-aimed to the opposite corners swung towards the garment's top
  (:func:`policy_side_fling`);
* ``execute: expert``: the expert's own action runs (its width, release point and lift,
  which no pixel of the policy can express) and its delta is put on the nearest pixel;
  only pixels within ``max_map_error_px`` are kept. A supervised target, biased upwards.

The expert's recentring drag (a DualPickPlace, when the garment lies out of the arms'
reach) has no policy pixel: it runs as the expert's own action, counts as a step and
stores no transition, so the episode goes on from the recentred garment.

The chosen-pixel loss says nothing about a view's other pixels, so after a few
demonstrations the argmax lands wherever the untrained values peak. ``margin_weight``
adds DQfD's large-margin loss (Hester et al. 2018) on every expert transition sampled:
the expert's pixel must beat the rest of its view by ``margin``
(:func:`~funnels.skills.policies.value_maps.margin_loss`).

Expert steps do not advance the epsilon schedule, so the exploration that follows
starts where ``exploration.start`` says.

**Training scores every view** (an exact argmax for the greedy choice), whatever the
policy's ``search`` setting, which applies when the trained policy acts.

**Parallel collection** runs on Ray: one actor per worker, each owning a
:class:`~funnels.robots.sim.backend.SimBackend` (a local Ray by default, an existing
cluster with ``ray_address``); ``workers=0`` runs in this process without Ray. The
learner uses a GPU when there is one (``device: auto``); workers act on their CPU.

**Resuming.** ``out_dir/checkpoint.pt`` (:func:`~funnels.skills.policies.value_maps.save_checkpoint`)
holds the weights, the optimiser, the step counters, the replay position, the RNG states
and the full training config; its metadata (category, views, network, version) is what
:func:`~funnels.skills.policies.value_maps.load_checkpoint` checks, so a checkpoint that
does not fit the config, or a corrupt file, is refused with what differs. Training from
scratch is the normal case: no checkpoint is needed. Ctrl-C saves a resumable
checkpoint with every completed transition (an in-process episode's finished steps
included; on Ray, episodes in flight are dropped).
"""

from __future__ import annotations

import contextlib
import csv
import inspect
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Mapping, Sequence

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from funnels.perception.goal import canonical_from_goal, goal_vertices
from funnels.perception.metrics import iou
from funnels.perception.reward import DELTA_REWARD_SCALE, PAPER_TAU, Rewards, delta_rewards, rewards
from funnels.perception.views import ViewStack, uv_to_rc
from funnels.robots.base import Action, DualPickPlace, Fling, MotionStatus, Observation, PickPlace, Pose2D, require_truth
from funnels.skills.evaluate import RayJoinError
from funnels.skills.policies.replay import SOURCES, Batch, ReplayBuffer, Transition
from funnels.skills.policies.value_maps import (
    PRIMITIVES,
    CheckpointError,
    FactorisedValueNet,
    Selection,
    ValueMapConfig,
    ValueMapPolicy,
    action_view_pixels,
    check_device,
    combine,
    decode_action,
    lift_view_pixels,
    load_checkpoint,
    margin_loss,
    resolve_device,
    save_checkpoint,
    select_action,
    static_valid_masks,
    value_loss,
)

TRAINING_KIND = "funnels.training"
TRAINING_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
CURVE_NAME = "curve.csv"
CURVE_COLUMNS = ("episodes", "steps", "updates", "source", "eps_primitive", "eps_params", "loss",
                 "mean_delta_ca", "start_iou", "final_iou", "eval_iou", "replay", "wall_s")
#: Training-config fields a resumed run must keep (they change what the data or the
#: weights mean); everything else (episodes, workers, lr, ...) may change on resume.
RESUME_FIXED = ("category", "policy", "delta_reward_scale", "loss", "alpha_rewards", "exploration", "seed")


class TrainingError(RuntimeError):
    """Training cannot start or resume (the message says why)."""


# ============================================================================= config
class ExplorationConfig(BaseModel):
    """Epsilon-greedy schedule: ``eps = max(minimum, start * 0.5 ** (policy_steps / half_life))``.

    Attributes:
        start: Epsilon at step 0 (paper: 1).
        half_life_primitive: Steps in which the primitive epsilon halves (paper 5000,
            public implementation 10000).
        half_life_params: Steps in which the action-parameter epsilon halves (paper
            2500, public implementation 5000).
        minimum: Floor of both epsilons.
    """

    model_config = ConfigDict(extra="forbid")
    start: float = Field(1.0, ge=0.0, le=1.0)
    half_life_primitive: float = Field(5000.0, gt=0)
    half_life_params: float = Field(2500.0, gt=0)
    minimum: float = Field(0.0, ge=0.0, le=1.0)

    def epsilons(self, policy_steps: int) -> tuple[float, float]:
        """(primitive, params) epsilons after ``policy_steps`` non-expert actions."""
        def eps(h: float) -> float:
            return max(self.minimum, self.start * 0.5 ** (policy_steps / h))
        return eps(self.half_life_primitive), eps(self.half_life_params)


class WarmStartConfig(BaseModel):
    """Expert demonstrations at the start of training (see the module docstring).

    Attributes:
        episodes: The first this many episodes are acted by the sim expert (0: none).
        execute: "mapped" runs the nearest policy action; "expert" runs the expert's.
        max_map_error_px: With "expert", demonstrations whose nearest pixel is further
            than this (view pixels) from the expert's points are not stored.
        margin_weight: Weight of DQfD's large-margin loss on demonstrations
            (:func:`~funnels.skills.policies.value_maps.margin_loss`; 0: the chosen-pixel
            loss only). It applies to every expert transition sampled, for the whole run.
        margin: The margin, in scaled delta rewards (DQfD: 0.8).
        margin_radius_px: View pixels around the expert's that get no margin.
    """

    model_config = ConfigDict(extra="forbid")
    episodes: int = Field(0, ge=0)
    execute: Literal["mapped", "expert"] = "mapped"
    max_map_error_px: float = Field(6.0, gt=0)
    margin_weight: float = Field(0.0, ge=0)
    margin: float = Field(0.8, gt=0)
    margin_radius_px: int = Field(2, ge=0)


class ReplayConfig(BaseModel):
    """The on-disk replay buffer (``out_dir/replay``)."""

    model_config = ConfigDict(extra="forbid")
    capacity: int = Field(100_000, ge=1)
    shard_size: int = Field(64, ge=1)
    dtype: Literal["float16", "float32"] = "float16"
    min_size: int = Field(8, ge=1, description="transitions stored before the first update")
    cache_shards: int = Field(64, ge=1)


class EvalConfig(BaseModel):
    """Periodic evaluation with ``funnels eval``'s episode runner (off by default).

    Attributes:
        every: Evaluate after every this many episodes (0: never).
        tasks: Task file (``funnels tasks generate``).
        n: Tasks evaluated.
        steps: Actions per evaluation episode (paper: 10).
    """

    model_config = ConfigDict(extra="forbid")
    every: int = Field(0, ge=0)
    tasks: str | None = None
    n: int = Field(4, ge=1)
    steps: int = Field(10, ge=1)

    @model_validator(mode="after")
    def _needs_tasks(self) -> EvalConfig:
        if self.every and not self.tasks:
            raise ValueError("eval.every needs eval.tasks (a task file)")
        return self


_SIM_KEYS: set[str] | None = None


def _sim_keys() -> set[str]:
    global _SIM_KEYS
    if _SIM_KEYS is None:
        from funnels.robots.sim.backend import SimBackend

        _SIM_KEYS = {n for n, p in inspect.signature(SimBackend.__init__).parameters.items()
                     if p.kind is p.KEYWORD_ONLY}
    return _SIM_KEYS


class TrainConfig(BaseModel):
    """Everything ``funnels train funnel`` needs; the defaults are the paper's values.

    Attributes:
        category: Garment category (also the policy's, checked on every load).
        policy: The network and views: ``variant`` ("paper", "compact",
            "implementation") plus any :class:`ValueMapConfig` field as an override.
        episodes: Episodes to train in all (paper: 12,500).
        steps_per_episode: Actions per training episode (paper: 8).
        kind: Task kind: "hard", "easy", or "mixed" (``hard_fraction`` hard).
        hard_fraction: Share of hard tasks when mixed (paper: 75 % of its tasks).
        split: Instance split tasks are generated from.
        tasks: A task file to train on instead (episode i uses task i mod n).
        sim: :class:`SimBackend` keyword arguments (image_size, vertex_budget, generation, ...).
        lr: Adam learning rate (paper 1e-4; public implementation 1e-3).
        weight_decay: Adam weight decay.
        loss: "mse" (paper) or "smooth_l1" (public implementation).
        batch_size: Transitions per update (not in the paper).
        updates_per_step: Learner updates per collected transition.
        grad_clip: Gradient norm clip (None: none).
        delta_reward_scale: Divisor of the delta rewards (public implementation 0.072).
        alpha_rewards: Alpha of the R_CA reported in curves (the targets are the two
            terms, so it does not change training).
        tau: Outlier threshold of the reward's best alignment (paper 0.3).
        exploration: Epsilon-greedy schedule.
        warm_start: Expert demonstrations.
        replay: The replay buffer.
        eval: Periodic evaluation.
        workers: Parallel sim workers on Ray (0: in this process, no Ray).
        checkpoint_every: Save after every this many episodes (and always at the end).
        max_refusals: Refused actions in a row that end an episode.
        refusal_target: A refused action (a blow-up, cloth off the table, out of reach)
            is stored as a transition with this target on both terms (scaled delta
            rewards, e.g. -1), so the policy learns to avoid what the backend refuses;
            None: not stored (the paper's loop has no refusals). Not counted as a step.
        reachability: Prefilter action points with the backend's arm IK (fewer refusals).
        device: "auto" (GPU when there is one), "cpu", "cuda", ...
        threads: Torch threads per process (None: torch's default).
        seed: Seeds tasks, exploration, initial weights and sampling.
    """

    model_config = ConfigDict(extra="forbid")

    category: str = "shirt"
    policy: dict[str, Any] = Field(default_factory=lambda: {"variant": "paper"})
    episodes: int = Field(12_500, ge=0)
    steps_per_episode: int = Field(8, ge=1)
    kind: Literal["hard", "easy", "mixed"] = "mixed"
    hard_fraction: float = Field(0.75, ge=0.0, le=1.0)
    split: Literal["train", "test"] = "train"
    tasks: str | None = None
    sim: dict[str, Any] = Field(default_factory=dict)
    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    loss: Literal["mse", "smooth_l1"] = "mse"
    batch_size: int = Field(32, ge=1)
    updates_per_step: float = Field(1.0, ge=0)
    grad_clip: float | None = Field(None, gt=0)
    delta_reward_scale: float = Field(DELTA_REWARD_SCALE, gt=0)
    alpha_rewards: float = Field(0.6, ge=0, le=1)
    tau: float = Field(PAPER_TAU, gt=0)
    exploration: ExplorationConfig = Field(default_factory=ExplorationConfig)
    warm_start: WarmStartConfig = Field(default_factory=WarmStartConfig)
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    workers: int = Field(2, ge=0)
    checkpoint_every: int = Field(10, ge=1)
    max_refusals: int = Field(3, ge=1)
    refusal_target: float | None = None
    reachability: bool = True
    device: str = "auto"
    threads: int | None = Field(None, ge=1)
    seed: int = Field(0, ge=0, le=2**32 - 1)  # numpy's seeds are unsigned 32-bit

    @field_validator("device")
    @classmethod
    def _device_spelling(cls, value: str) -> str:
        check_device(value)
        return value

    @field_validator("category")
    @classmethod
    def _known_category(cls, value: str) -> str:
        from funnels.robots.sim.garments import CATEGORIES

        if value not in CATEGORIES:
            raise ValueError(f"unknown category {value!r} (known: {', '.join(CATEGORIES)})")
        return value

    @field_validator("sim")
    @classmethod
    def _known_sim_keys(cls, value: dict[str, Any]) -> dict[str, Any]:
        reserved = {"seed", "category", "kind", "split"}
        bad = sorted(set(value) & reserved)
        if bad:
            raise ValueError(f"set {', '.join(bad)} at the top level of the training config, not under sim")
        unknown = sorted(set(value) - _sim_keys())
        if unknown:
            raise ValueError(f"SimBackend has no setting {', '.join(map(repr, unknown))}; "
                             f"settings: {', '.join(sorted(_sim_keys() - reserved))}")
        return value

    @model_validator(mode="after")
    def _valid_policy(self) -> TrainConfig:
        self.value_map_config()  # raises ValueError (with the field) if the policy is invalid
        return self

    def value_map_config(self) -> ValueMapConfig:
        """The policy's :class:`ValueMapConfig` (its category is the training category)."""
        opts = dict(self.policy)
        variant = opts.pop("variant", "paper")
        presets = {"paper": ValueMapConfig.paper, "compact": ValueMapConfig.compact,
                   "implementation": ValueMapConfig.implementation}
        if variant not in presets:
            raise ValueError(f"policy.variant: unknown variant {variant!r} (known: {', '.join(presets)})")
        if "category" in opts and opts["category"] != self.category:
            raise ValueError(f"policy.category {opts['category']!r} differs from category {self.category!r}; "
                             "set only the top-level category")
        opts["category"] = self.category
        return presets[variant](**opts)


def load_train_config(path: str | os.PathLike[str], overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """Read a training config YAML, every problem reported as ``file:line:column: message``.

    A file may start from another: ``base: other.yaml`` (relative to the file) takes that
    file's settings, and this file's replace them, mappings (``policy``, ``warm_start``,
    ...) key by key. A problem is reported in the file its value came from.

    Args:
        path: The YAML file (a mapping of :class:`TrainConfig` fields, and ``base``).
        overrides: Top-level fields set on top of the file (e.g. from the command line).

    Raises:
        funnels.behaviours.errors.TreeError: With one diagnostic per problem.
    """
    from funnels.behaviours.errors import Diagnostic, TreeError

    layers = _config_layers(Path(path))  # most basic first
    data: dict[str, Any] = {}
    for _, doc in layers:
        data = _merged(data, {k: v for k, v in doc.plain().items() if k != "base"})
    data.update(overrides or {})

    def where(loc: tuple[Any, ...], msg: str) -> Diagnostic:
        """In the most specific file that sets the deepest part of ``loc``."""
        depth = [(doc.depth(loc), i) for i, (_, doc) in enumerate(layers)]
        _, i = max(depth)
        display, doc = layers[i]
        line, col = doc.at(loc)
        return Diagnostic(display, line, col, msg)

    policy = data.get("policy")
    if isinstance(policy, dict):  # check the policy's own fields first, for exact positions
        opts = {k: v for k, v in policy.items() if k not in ("variant", "category")}
        preset = {"compact": ValueMapConfig.compact,
                  "implementation": ValueMapConfig.implementation}.get(policy.get("variant"), ValueMapConfig.paper)
        try:
            preset(**opts)
        except ValidationError as exc:
            problems = []
            for err in exc.errors():
                loc = ("policy", *err["loc"])
                msg = err["msg"].removeprefix("Value error, ")
                problems.append(where(loc, f"'{'.'.join(map(str, loc))}': {msg}"))
            raise TreeError(problems) from None
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = tuple(err["loc"])
            dotted = ".".join(map(str, loc)) or "(top level)"
            msg = err["msg"].removeprefix("Value error, ")
            problems.append(where(loc, f"'{dotted}': {msg}"))
        raise TreeError(problems) from None


def _config_layers(path: Path) -> list[tuple[str, Any]]:
    """``(display path, YNode)`` of a training config and the ``base`` files under it, most
    basic first."""
    from funnels.behaviours.errors import Diagnostic, TreeError, display_path
    from funnels.behaviours.source import read_yaml

    layers: list[tuple[str, Any]] = []
    seen: list[Path] = []
    while True:
        display = display_path(path)
        doc = read_yaml(path, display)
        if not isinstance(doc.value, dict):
            raise TreeError([Diagnostic(display, doc.line, doc.column, "expected a mapping of training settings")])
        layers.insert(0, (display, doc))
        seen.append(path.resolve())
        base = doc.value.get("base")
        if base is None:
            return layers
        line, col = doc.at(("base",))
        if not isinstance(base.value, str) or not base.value:
            raise TreeError([Diagnostic(display, line, col, f"'base': expected the path of a training config "
                                                          f"(relative to this file), found {base.plain()!r}")])
        path = (seen[-1].parent / base.value)
        if not path.is_file():
            raise TreeError([Diagnostic(display, line, col, f"'base': no such file {display_path(path)}")])
        if path.resolve() in seen:
            raise TreeError([Diagnostic(display, line, col, f"'base': {base.value} is based on this file "
                                                          "(a cycle)")])


def _merged(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, mappings merged key by key."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def dump_train_config(config: TrainConfig, path: str | os.PathLike[str]) -> Path:
    """Write ``config`` as YAML that :func:`load_train_config` reads back to the same config."""
    import yaml

    path = Path(path)
    text = yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False, default_flow_style=None, width=100)
    path.write_text("# funnels training config (written by funnels train funnel)\n" + text)
    return path


# ======================================================================== acting
class ArmReach:
    """``reachable(points (N, 3)) -> (N,) bool``: a point either UR5 can reach top-down.

    Wraps :meth:`funnels.robots.kinematics.DualArm.reachable`. "Either arm" rather than
    "both": a pick&place uses one arm, and each fling grasp is taken by the arm on its
    side; the backend's full plan check (paths, clearance) still decides. Points below
    the table are lifted to it, as the sim backend does before planning.
    """

    def __init__(self, arms: Any) -> None:
        self.arms = arms

    def __call__(self, points: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64)).copy()
        pts[:, 2] = np.maximum(pts[:, 2], 0.0)
        out = np.zeros(len(pts), bool)
        for i, p in enumerate(pts):
            for arm in self.arms.arms:
                if self.arms.reachable(arm, p)[0]:
                    out[i] = True
                    break
        return out


@dataclass
class Choice:
    """An action chosen for training, with what the replay buffer needs."""

    action: Action
    selection: Selection | None  # None: an expert action no policy pixel expresses (stored nowhere)
    stack: ViewStack | None
    source: str  # "explore", "greedy", "expert"
    map_error: float = 0.0  # expert demonstrations: view-pixel distance to the expert's points


def _mask(obs: Observation) -> np.ndarray:
    return np.asarray(require_truth(obs, "mask", "training"), dtype=bool)


def _points_fn(stack: ViewStack, obs: Observation, config: ValueMapConfig) -> Callable[..., np.ndarray]:
    def points(p: np.ndarray, k: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        vrc = action_view_pixels(p, rows, cols, config)
        return lift_view_pixels(stack, np.repeat(k, 2), vrc.reshape(-1, 2), obs).reshape(-1, 2, 3)
    return points


def choose_action(policy: ValueMapPolicy, obs: Observation, target: Pose2D, epsilon: tuple[float, float],
                  rng: np.random.Generator, *, exclude: set[tuple[int, int, int, int]] | None = None,
                  reachable: Callable[[np.ndarray], np.ndarray] | None = None) -> Choice:
    """Epsilon-greedy over primitives and over action parameters (two independent draws).

    Args:
        policy: The current policy (its network scores every view when needed).
        obs: Observation with the sim's truth mask.
        target: Goal pose.
        epsilon: (primitive, params) exploration probabilities.
        rng: Random source.
        exclude: Selection keys not to choose (refused this step).
        reachable: Point reachability prefilter.

    Raises:
        ValueError: No valid pixel for any primitive.
    """
    cfg = policy.config
    mask = _mask(obs)
    stack = policy.build_views(obs, target, mask)
    valid = static_valid_masks(stack.lookup(mask), stack.rotations + stack.base_angle, cfg)
    exclude = exclude or set()
    points = _points_fn(stack, obs, cfg)
    available = [i for i in range(len(PRIMITIVES)) if valid[i].any()]
    if not available:
        raise ValueError(f"no valid pixel: the cloth mask covers {int(mask.sum())} px")
    explore_p = bool(rng.random() < epsilon[0])
    explore_a = bool(rng.random() < epsilon[1])
    comb: np.ndarray | None = None
    if not (explore_p and explore_a):
        maps = policy.evaluate(stack.views)  # (K, 2, 2, R, R)
        comb = np.asarray(combine(maps, cfg.alpha)).transpose(1, 0, 2, 3)  # (2, K, R, R)

    def pick(values: np.ndarray, prims: Sequence[int]) -> Selection | None:
        v = valid.copy()
        for i in range(len(PRIMITIVES)):
            if i not in prims:
                v[i] = False
        return select_action(np.where(v, values, -np.inf), v, points=points, reachable=reachable, exclude=exclude)

    order = list(rng.permutation(available)) if explore_p else [None]
    for prim in order:
        prims = available if prim is None else [int(prim)]
        if explore_a:
            if prim is None:  # the greedy primitive, random parameters within it
                best = pick(comb, prims)
                if best is None:
                    continue
                prims = [PRIMITIVES.index(best.primitive)]
            sel = pick(rng.random(valid.shape).astype(np.float32), prims)
        else:
            sel = pick(comb, prims)
        if sel is not None:
            source = "explore" if (explore_a or explore_p) else "greedy"
            return Choice(decode_action(sel, stack, obs, cfg, target), sel, stack, source)
    raise ValueError("no valid, reachable pixel left for any primitive")


def nearest_selection(action: Action, stack: ViewStack, obs: Observation, config: ValueMapConfig,
                      valid: np.ndarray) -> tuple[Selection, float]:
    """The policy pixel whose decoded action is nearest ``action`` (an expert's).

    For every view, the action's two points (fling: left, right grasp, either order;
    pick&place: pick, place) are mapped into the view, and the pixel is where the
    policy's fixed offsets fit them best (least squares: the mean of the two points
    minus their offsets), moved to the nearest valid pixel; the error is the mean
    view-pixel distance left plus that move. The fling's swing direction is not
    matched: the policy's follows from its view (always towards the view's up, with
    the left grasp on the left arm's side), and the expert's convention differs.

    Returns:
        The selection and its error in view pixels.

    Raises:
        ValueError: Not a Fling or PickPlace, or no valid pixel at all.
    """
    if isinstance(action, Fling):
        p, pts = 0, [action.left, action.right]
    elif isinstance(action, PickPlace):
        p, pts = 1, [action.pick, action.place]
    else:
        raise ValueError(f"cannot map a {type(action).__name__} to a policy pixel")
    cam = obs.camera
    img = uv_to_rc(cam.table_to_pixel(np.asarray(pts, dtype=np.float64)))  # (2, 2) row, col
    k_all, r = len(stack), stack.resolution
    ks = np.repeat(np.arange(k_all), 2)
    v = stack.image_to_view(ks, np.tile(img, (k_all, 1))).reshape(k_all, 2, 2)
    off = action_view_pixels(np.array([p]), np.array([0]), np.array([0]), config)[0]  # (2, 2)
    orders = [v, v[:, ::-1]] if p == 0 else [v]
    grid = np.stack(np.mgrid[0:r, 0:r], axis=-1).reshape(-1, 2).astype(np.float64)  # (R*R, 2)
    best: tuple[float, int, int, int] | None = None
    for o in orders:
        centre = (o - off[None]).mean(axis=1)  # (K, 2) least-squares pixel, off-grid
        err = np.linalg.norm(o - off[None] - centre[:, None], axis=2).mean(axis=1)
        for k in np.argsort(err):
            if best is not None and err[k] >= best[0]:
                break  # sorted: nothing further can beat it
            ok = valid[p, k].ravel()
            if not ok.any():
                continue
            # The nearest valid pixel to the fitted one; moving there adds its distance.
            d = np.linalg.norm(grid[ok] - centre[k], axis=1)
            j = int(d.argmin())
            total = float(err[k] + d[j])
            if best is None or total < best[0]:
                row, col = (int(x) for x in grid[ok][j])
                best = (total, int(k), row, col)
    if best is None:
        raise ValueError(f"no valid {PRIMITIVES[p]} pixel in any view")
    e, k, row, col = best
    return Selection(PRIMITIVES[p], k, row, col, -e), e


def policy_side_fling(expert: Any, obs: Observation, target: Pose2D, fling: Fling) -> Fling:
    """The expert's fling re-aimed for the policy's fling convention.

    The policy's flings always swing towards the view's up with the left grasp on the
    left arm's side (total view angle within +-90 deg), and the cloth lands extending
    from the grasp line towards the swing. The expert grasps the garment's top corners
    (shoulders) and swings the other way, which no policy pixel can express: mapped
    as it is, it lands the garment upside down. Re-aimed, it grasps the opposite pair
    (waist corners for a shirt) and swings towards the garment's top, the same landing
    the expert aims for, reachable by the policy's primitive.
    """
    from funnels.skills.policies.expert import GRASP_PAIRS

    truth = obs.truth or {}
    ids = truth.get("keypoint_ids", {})
    verts = np.asarray(truth["vertices"], dtype=np.float64)
    canonical = canonical_from_goal(truth["goal_vertices"], Pose2D(*truth["goal_pose"]))
    pairs = [p for p in GRASP_PAIRS if p[0] in ids and p[1] in ids]
    if len(pairs) < 2:
        return fling  # a garment with one grasp pair: nothing to re-aim to
    visible = np.flatnonzero(expert.visible(obs, verts))
    if visible.size < 2:
        return fling
    pair = pairs[1]  # the expert uses the first pair the garment has
    grasps = []
    for name in pair:
        d = np.linalg.norm(canonical[visible, :2] - canonical[ids[name], :2], axis=1)
        grasps.append(int(visible[d.argmin()]))
    if grasps[0] == grasps[1]:
        return fling
    direction = (-fling.direction[0], -fling.direction[1])
    return Fling(left=tuple(float(c) for c in verts[grasps[0]]), right=tuple(float(c) for c in verts[grasps[1]]),
                 height=fling.height, direction=direction)


#: Pixels a mapped expert action is tried at (nearest first) until the backend's dry run passes one.
MAP_FEASIBLE_TRIES = 8


def expert_choice(expert: Any, policy: ValueMapPolicy, obs: Observation, target: Pose2D, *,
                  refused: Sequence[Action] = (), execute: Literal["mapped", "expert"] = "mapped",
                  exclude: set[tuple[int, int, int, int]] = frozenset(),
                  feasible: Callable[[Action], str | None] | None = None) -> Choice:
    """The expert's action mapped to the policy's nearest pixel (see the module docstring).

    With ``execute="mapped"`` an expert fling is first re-aimed for the policy's fling
    convention (:func:`policy_side_fling`). ``exclude``: selection keys refused on this
    cloth; the expert only knows the mapped actions it was refused, which are not its
    own, so it proposes the same action again, and without this it maps to the same
    refused pixel until the episode ends (measured: whole warm-start episodes lost).
    ``feasible``: the backend's dry run, given to the expert (which then offers a fling the
    arms can do, as in a tree); a mapped action it refuses (an arm out of reach, the arms
    too close) is mapped again to the next nearest pixel, up to :data:`MAP_FEASIBLE_TRIES`
    times.
    """
    cfg = policy.config
    # With the dry run the expert picks a fling the arms can do (or recentres), as in a tree.
    action = expert.act(obs, target, primitives=PRIMITIVES, refused=refused, feasible=feasible)
    if isinstance(action, DualPickPlace):  # a recentring drag: runs as it is, teaches nothing
        return Choice(action, None, None, "expert")
    if execute == "mapped" and isinstance(action, Fling):
        action = policy_side_fling(expert, obs, target, action)
    mask = _mask(obs)
    stack = policy.build_views(obs, target, mask)
    valid = static_valid_masks(stack.lookup(mask), stack.rotations + stack.base_angle, cfg)
    for p, k, row, col in exclude:
        valid[p, k, row, col] = False
    for _ in range(MAP_FEASIBLE_TRIES if execute == "mapped" and feasible is not None else 1):
        sel, err = nearest_selection(action, stack, obs, cfg, valid)
        run = decode_action(sel, stack, obs, cfg, target) if execute == "mapped" else action
        if feasible is None or execute != "mapped" or feasible(run) is None:
            break
        valid[sel.key] = False  # the last one left is run and refused, with its reason
    return Choice(run, sel, stack, "expert", err)


# ====================================================================== episodes
def state_rewards(obs: Observation, target: Pose2D, *, alpha: float = 0.6, tau: float = PAPER_TAU) -> Rewards:
    """R_unf, R_C, R_A, R_CA of the true state against the canonical garment at ``target``."""
    truth = obs.truth or {}
    goal_now = require_truth(obs, "goal_vertices", "training")
    canonical = canonical_from_goal(goal_now, Pose2D(*truth["goal_pose"]))
    return rewards(truth["vertices"], goal_vertices(canonical, target), canonical=canonical,
                   mirror_index=truth.get("mirror_index"), alpha=alpha, tau=tau)


def _mask_iou(obs: Observation, target: Pose2D) -> float:
    """IoU of the true cloth mask with the goal mask (the sim's truth, cheap)."""
    from funnels.perception.goal import rasterize_mask

    truth = obs.truth or {}
    canonical = canonical_from_goal(truth["goal_vertices"], Pose2D(*truth["goal_pose"]))
    goal = rasterize_mask(obs.camera, goal_vertices(canonical, target), truth["triangles"])
    return float(iou(np.asarray(truth["mask"], bool), goal))


def executed(transitions: Sequence[Transition]) -> list[Transition]:
    """The transitions of actions that ran: all but the refused ones (``refusal_target``)."""
    return [t for t in transitions if t.source != "refused"]


@dataclass
class EpisodeStats:
    """What one training episode produced.

    Attributes:
        episode: Global episode index.
        source: "expert" (warm start) or "policy".
        transitions: Every executed action's transition, in order (with the refused
            ones, source "refused", when the config stores them).
        refusals: Actions the backend refused.
        start_iou, final_iou: Mask IoU before the first and after the last action.
        start_r_ca, final_r_ca: R_CA (distance) before and after.
        wall_s: Wall time of the episode.
        epsilon: The (primitive, params) epsilons it ran with.
        error: Why it ended early ("" when it ran all its steps).
        map_errors: Expert demonstrations' view-pixel mapping errors.
        unmapped: Expert actions run without a transition (recentring drags).
        step_ious: Mask IoU after each executed action, in order.
    """

    episode: int
    source: str
    transitions: list[Transition] = field(default_factory=list)
    refusals: int = 0
    start_iou: float = float("nan")
    final_iou: float = float("nan")
    start_r_ca: float = float("nan")
    final_r_ca: float = float("nan")
    wall_s: float = 0.0
    epsilon: tuple[float, float] = (0.0, 0.0)
    error: str = ""
    map_errors: list[float] = field(default_factory=list)
    unmapped: int = 0
    step_ious: list[float] = field(default_factory=list)

    @property
    def executed(self) -> list[Transition]:
        """The transitions of actions that ran (not the refused ones)."""
        return executed(self.transitions)

    @property
    def mean_delta_ca(self) -> float:
        done = self.executed
        return float(np.mean([t.delta_ca for t in done])) if done else float("nan")


def run_motion(backend: Any, action: Action, max_polls: int = 100_000) -> tuple[bool, str]:
    """Start ``action`` and poll it to the end; (succeeded, reason)."""
    motion = backend.start(action)
    for _ in range(max_polls):
        status = motion.poll()
        if status is not MotionStatus.RUNNING:
            return status is MotionStatus.SUCCESS, getattr(motion, "reason", "") or ""
    motion.cancel()
    return False, f"motion did not end within {max_polls} polls"


def collect_episode(backend: Any, policy: ValueMapPolicy, epsilon: tuple[float, float], *, steps: int = 8,
                    rng: np.random.Generator | None = None, task: Any = None, episode: int = 0,
                    target: Pose2D | None = None, expert: Any = None,
                    expert_execute: Literal["mapped", "expert"] = "mapped", max_map_error_px: float = 6.0,
                    reachable: Callable[[np.ndarray], np.ndarray] | None = None,
                    delta_scale: float = DELTA_REWARD_SCALE, alpha: float = 0.6, tau: float = PAPER_TAU,
                    max_refusals: int = 3, refusal_target: float | None = None,
                    sink: list[Transition] | None = None,
                    choose_expert: Callable[..., Any] | None = None) -> EpisodeStats:
    """One training episode of ``steps`` executed actions; rewards from the sim's truth.

    Args:
        backend: A backend with privileged truth (the sim); reset to ``task`` first
            unless ``task`` is None (then the current state is used).
        policy: The policy whose network scores the views.
        epsilon: (primitive, params) exploration probabilities.
        steps: Executed actions (refused ones do not count).
        rng: Random source (default: seeded from ``episode``).
        task: The task to reset to.
        episode: Global episode index (stored with the transitions).
        target: Goal pose; default the task's (the observation's ``goal_pose``).
        expert: If given, the expert acts (warm start) instead of epsilon-greedy.
        expert_execute: "mapped" or "expert" (see the module docstring).
        max_map_error_px: With "expert", demonstrations mapped further are not stored.
        reachable: Point reachability prefilter for the policy's choices.
        delta_scale: Divisor of the delta rewards.
        alpha, tau: Reward parameters (alpha only changes the reported dR_CA).
        max_refusals: Refused actions in a row that end the episode.
        refusal_target: Store each refused action chosen at a pixel with this target on
            both terms (source "refused"); None: refusals store nothing.
        sink: Transitions are also appended here as they happen (so an interrupted
            episode's finished steps are not lost).
        choose_expert: In place of :func:`expert_choice` (same arguments), e.g. a bench's
            variant of what the expert's episodes execute.

    Returns:
        The :class:`EpisodeStats`.
    """
    t0 = time.perf_counter()
    rng = rng if rng is not None else np.random.default_rng(episode)
    if task is not None:
        backend.reset(task)
    obs = backend.observe()
    if target is None:
        target = Pose2D(*require_truth(obs, "goal_pose", "training"))
    stats = EpisodeStats(episode, "expert" if expert is not None else "policy", epsilon=tuple(epsilon))
    before = state_rewards(obs, target, alpha=alpha, tau=tau)
    stats.start_iou, stats.start_r_ca = _mask_iou(obs, target), before.r_ca
    step = 0
    refused: list[Action] = []
    exclude: set[tuple[int, int, int, int]] = set()

    def pixel_ran(choice: Choice) -> bool:
        """Whether the chosen pixel stands for the action that ran (the expert's own
        action, with ``execute: expert``, only when it maps within ``max_map_error_px``)."""
        return not (choice.source == "expert" and expert_execute == "expert" and choice.map_error > max_map_error_px)

    def keep(choice: Choice, at_step: int, target_ca: tuple[float, float], d_ca: float, d_unf: float,
             source: str) -> None:
        sel = choice.selection
        t = Transition(view=choice.stack.views[sel.view].copy(), primitive=PRIMITIVES.index(sel.primitive),
                       row=sel.row, col=sel.col, target=target_ca, delta_ca=d_ca, delta_unf=d_unf,
                       episode=episode, step=at_step, source=source, view_index=sel.view)
        stats.transitions.append(t)
        if sink is not None:
            sink.append(t)

    while step < steps:
        try:
            if expert is not None:
                choice = (choose_expert or expert_choice)(expert, policy, obs, target, refused=refused,
                                                          execute=expert_execute, exclude=exclude,
                                                          feasible=getattr(backend, "check", None))
            else:
                choice = choose_action(policy, obs, target, epsilon, rng, exclude=exclude, reachable=reachable)
        except ValueError as exc:
            stats.error = f"step {step}: no action ({exc})"
            break
        ok, reason = run_motion(backend, choice.action)
        if not ok:
            # A refused action moved nothing; a fault mid-motion restored the last good
            # state (or, off the table, the action's start): measure again either way.
            obs = backend.observe()
            before = state_rewards(obs, target, alpha=alpha, tau=tau)
            stats.refusals += 1
            refused.append(choice.action)
            if choice.selection is not None:
                exclude.add(choice.selection.key)
                if refusal_target is not None and pixel_ran(choice):
                    keep(choice, step, (refusal_target, refusal_target), 0.0, 0.0, "refused")
            if len(refused) >= max_refusals:
                stats.error = f"step {step}: {len(refused)} actions refused in a row; last: {reason}"
                break
            continue
        refused.clear()
        exclude.clear()
        obs = backend.observe()
        after = state_rewards(obs, target, alpha=alpha, tau=tau)
        stats.step_ious.append(_mask_iou(obs, target))
        d = delta_rewards(before, after, delta_scale)
        before = after
        step += 1
        if choice.selection is None:
            stats.unmapped += 1
            continue
        if choice.source == "expert":
            stats.map_errors.append(choice.map_error)
        if not pixel_ran(choice):
            continue  # the label would sit on a pixel whose action differs too much
        keep(choice, step - 1, (d.c, d.a), d.ca, d.unf, choice.source)
    stats.final_iou, stats.final_r_ca = _mask_iou(obs, target), before.r_ca
    stats.wall_s = time.perf_counter() - t0
    return stats


def make_sim(config: TrainConfig, worker: int = 0) -> Any:
    """The training sim of one worker."""
    from funnels.robots.sim.backend import SimBackend

    return SimBackend(seed=config.seed * 1000 + worker, category=config.category, split=config.split,
                      **config.sim)


def episode_task(config: TrainConfig, backend: Any, episode: int, tasks: list[Any] | None = None) -> Any:
    """The task of global episode ``episode``: from the task file, or generated from the seed.

    Generated tasks depend only on (seed, episode), so every worker and every resume
    produces the same task for the same episode (up to the simulator's own
    non-determinism with self-collision).
    """
    if tasks:
        return tasks[episode % len(tasks)]
    from funnels.robots.sim.garments import seeds_for_split
    from funnels.robots.sim.tasks import make_task

    rng = np.random.default_rng([config.seed, episode, 17])
    kind = config.kind if config.kind != "mixed" else ("hard" if rng.random() < config.hard_fraction else "easy")
    last: Exception | None = None
    for _ in range(5):  # generation can blow up for an instance (it retries draws itself): next one
        inst = seeds_for_split(config.category, config.split, 1, start=int(rng.integers(0, 1_000_000)))[0]
        try:
            return make_task(config.category, kind, inst, config.seed * 1_000_003 + episode, world=backend.world,
                             vertex_budget=backend.vertex_budget, gen=backend.generation, scene=backend.scene)
        except RuntimeError as exc:
            last = exc
    raise RuntimeError(f"episode {episode}: task generation failed for 5 instances ({last})")


class Collector:
    """A data-collection worker: one sim, one policy copy, the expert (a Ray actor's body).

    Args:
        config: The training config, as :meth:`TrainConfig.model_dump` (plain, for Ray).
        worker: Worker index (seeds its sim).
    """

    def __init__(self, config: Mapping[str, Any], worker: int = 0) -> None:
        from funnels.skills.policies.expert import ExpertPolicy

        self.config = TrainConfig.model_validate(dict(config))
        if self.config.threads:
            torch.set_num_threads(self.config.threads)
        self.worker = worker
        self.backend = make_sim(self.config, worker)
        self.policy = ValueMapPolicy(self.config.value_map_config(), seed=self.config.seed)
        self.expert = ExpertPolicy()
        self.reachable = ArmReach(self.backend.kin) if self.config.reachability else None
        self.tasks = None
        if self.config.tasks:
            from funnels.robots.sim.tasks import load_tasks

            self.tasks = load_tasks(self.config.tasks)
        self.sink: list[Transition] = []

    def set_weights(self, state_dict: Mapping[str, Any]) -> None:
        model = FactorisedValueNet(self.policy.config)
        model.load_state_dict({k: torch.as_tensor(v) for k, v in state_dict.items()})
        self.policy.set_model(model)

    def set_model(self, model: FactorisedValueNet) -> None:
        """In-process: act with the learner's model itself (no copy of the weights)."""
        self.policy.set_model(model)

    def run(self, episode: int, epsilon: tuple[float, float], expert: bool,
            weights: Mapping[str, Any] | None = None) -> EpisodeStats:
        """Run global episode ``episode`` (weights first, when given)."""
        if weights is not None:
            self.set_weights(weights)
        c = self.config
        self.sink = []
        try:
            task = episode_task(c, self.backend, episode, self.tasks)
        except RuntimeError as exc:  # a broken task must not end the training
            return EpisodeStats(episode, "expert" if expert else "policy", epsilon=tuple(epsilon), error=str(exc))
        return collect_episode(
            self.backend, self.policy, epsilon, steps=c.steps_per_episode,
            rng=np.random.default_rng([c.seed, episode, 23]), task=task, episode=episode,
            expert=self.expert if expert else None, expert_execute=c.warm_start.execute,
            max_map_error_px=c.warm_start.max_map_error_px, reachable=self.reachable,
            delta_scale=c.delta_reward_scale, alpha=c.alpha_rewards, tau=c.tau, max_refusals=c.max_refusals,
            refusal_target=c.refusal_target, sink=self.sink)

    def close(self) -> None:
        self.backend.close()


# ======================================================================== learner
class Learner:
    """Adam on the chosen-pixel loss of both reward terms (train-mode BatchNorm), plus,
    with ``margin_weight``, DQfD's large-margin loss on the batch's expert transitions.

    Args:
        model: The network (moved to ``device``).
        lr: Learning rate.
        weight_decay: Adam weight decay.
        loss: "mse" (paper) or "smooth_l1" (public implementation).
        grad_clip: Gradient-norm clip, or None.
        device: Where the network trains.
        margin_weight, margin, margin_radius: See :class:`WarmStartConfig`.
    """

    def __init__(self, model: FactorisedValueNet, *, lr: float = 1e-4, weight_decay: float = 0.0,
                 loss: Literal["mse", "smooth_l1"] = "mse", grad_clip: float | None = None,
                 device: str | torch.device = "cpu", margin_weight: float = 0.0, margin: float = 0.8,
                 margin_radius: int = 2) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.loss_kind = loss
        self.grad_clip = grad_clip
        self.margin_weight, self.margin, self.margin_radius = margin_weight, margin, margin_radius
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=lr, weight_decay=weight_decay)

    def _tensors(self, batch: Batch) -> tuple[torch.Tensor, ...]:
        d = self.device
        return (torch.from_numpy(batch.views).to(d), torch.from_numpy(batch.primitive).to(d),
                torch.from_numpy(batch.row).to(d), torch.from_numpy(batch.col).to(d),
                torch.from_numpy(batch.target).to(d))

    def _loss(self, maps: torch.Tensor, batch: Batch, p: torch.Tensor, r: torch.Tensor, c: torch.Tensor,
              y: torch.Tensor) -> torch.Tensor:
        loss = value_loss(maps, p, r, c, y, self.loss_kind)
        source = batch.extra.get("source")
        if self.margin_weight > 0 and source is not None:
            expert = torch.from_numpy(np.asarray(source) == SOURCES.index("expert")).to(self.device)
            if bool(expert.any()):
                share = float(expert.float().mean())  # a batch's mean over all its transitions
                loss = loss + self.margin_weight * share * margin_loss(
                    maps[expert], p[expert], r[expert], c[expert], self.model.config.alpha, self.margin,
                    self.margin_radius)
        return loss

    def update(self, batch: Batch) -> float:
        """One Adam step on ``batch``; returns its loss before the step."""
        x, p, r, c, y = self._tensors(batch)
        self.model.train()
        loss = self._loss(self.model(x), batch, p, r, c, y)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        return float(loss.detach())

    def evaluate(self, batch: Batch) -> float:
        """The loss on ``batch`` in eval mode (running BatchNorm statistics), no update."""
        x, p, r, c, y = self._tensors(batch)
        self.model.eval()
        with torch.no_grad():
            return float(self._loss(self.model(x), batch, p, r, c, y))

    def cpu_state(self) -> dict[str, torch.Tensor]:
        """The weights on the CPU (what workers get)."""
        return {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}


# ========================================================================== train
@dataclass
class _Counters:
    episodes: int = 0  # completed
    next_episode: int = 0  # next global episode index to dispatch
    steps: int = 0  # executed actions stored or not
    policy_steps: int = 0  # non-expert actions (the epsilon clock)
    expert_steps: int = 0
    updates: int = 0
    wall_s: float = 0.0

    def plain(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _config_differences(old: Mapping[str, Any], new: Mapping[str, Any], keys: Sequence[str]) -> list[str]:
    out = []
    for k in keys:
        if old.get(k) != new.get(k):
            out.append(f"{k}: checkpoint {old.get(k)!r}, config {new.get(k)!r}")
    return out


class _Pool:
    """The collectors: in-process (workers=0) or Ray actors."""

    def __init__(self, config: TrainConfig, workers: int, ray_address: str | None) -> None:
        self.ray = None
        self.local: Collector | None = None
        self.actors: list[Any] = []
        plain = config.model_dump(mode="json")
        if workers == 0 and ray_address is None:
            self.local = Collector(plain, 0)
            return
        from funnels.skills.evaluate import init_ray

        self.ray = ray = init_ray(workers, ray_address)
        remote = ray.remote(num_cpus=1)(Collector)
        self.actors = [remote.remote(plain, i) for i in range(max(workers, 1))]

    @property
    def size(self) -> int:
        return 1 if self.local is not None else len(self.actors)

    def close(self) -> None:
        if self.local is not None:
            self.local.close()
        for a in self.actors:
            try:
                self.ray.kill(a)
            except Exception:  # already gone
                pass


def train(config: TrainConfig, out_dir: str | os.PathLike[str], resume: bool = True,
          ray_address: str | None = None, progress: bool = True, *, workers: int | None = None,
          max_episodes: int | None = None, time_limit_s: float | None = None,
          init_from: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Train (or resume training) a funnel policy; see the module docstring.

    Args:
        config: The training config.
        out_dir: Where the checkpoint (``checkpoint.pt``), the curve (``curve.csv``),
            the config used (``config.yaml``) and the replay buffer (``replay/``) live.
        resume: Continue from ``out_dir/checkpoint.pt`` when it exists (it must match the
            config). False with an existing checkpoint is refused (nothing is deleted).
        ray_address: Join this Ray cluster for the workers (default: a local Ray).
        progress: Print a progress line per episode on stderr.
        workers: Overrides ``config.workers`` (0: in this process, no Ray).
        max_episodes: Stop after this many episodes in this call (for training in chunks).
        time_limit_s: Stop dispatching new episodes after this many seconds in this call.
        init_from: A new run (no checkpoint in ``out_dir`` yet) starts from this
            checkpoint's weights (a shipped policy or another run's; it must fit the config's
            network and views) with a fresh optimiser, replay buffer and counters: more
            training on top of it. A run that has a checkpoint resumes it, as without.

    Returns:
        A summary: counters, last loss, checkpoint path, whether it was interrupted.

    Raises:
        CheckpointError: The checkpoint is corrupt or does not match the config.
        TrainingError: The training config differs in a field a resume must keep, or
            ``resume=False`` with a checkpoint present.
    """
    out = Path(out_dir)
    try:
        device = resolve_device(config.device)
    except ValueError as exc:  # a GPU asked for where there is none
        raise TrainingError(f"config device: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / CHECKPOINT_NAME
    vcfg = config.value_map_config()
    if config.threads:
        torch.set_num_threads(config.threads)
    counters = _Counters()
    sample_rng = np.random.default_rng([config.seed, 29])
    optimizer_state = None
    replay_count: int | None = None
    started_from: str | None = None  # the weights a fine-tuning run started from, kept in its checkpoints
    if ckpt.exists():
        if not resume:
            raise TrainingError(f"{ckpt} exists; resume it, or train into another directory")
        loaded = load_checkpoint(ckpt, vcfg, map_location="cpu")
        extra = loaded.extra
        if extra.get("kind") != TRAINING_KIND:
            raise CheckpointError(f"checkpoint {ckpt} is a policy checkpoint without training state "
                                  f"(kind: expected {TRAINING_KIND!r}, found {extra.get('kind')!r})")
        diffs = _config_differences(extra.get("train_config", {}), config.model_dump(mode="json"), RESUME_FIXED)
        if diffs:
            raise TrainingError(f"checkpoint {ckpt} was trained with another config: " + "; ".join(diffs))
        model = loaded.model
        optimizer_state = loaded.optimizer_state
        started_from = extra.get("init_from")
        counters = _Counters(**{k: v for k, v in extra.get("counters", {}).items() if k in _Counters().__dict__})
        replay_count = int(extra.get("replay", {}).get("count", 0))
        if "sample_rng" in extra:
            sample_rng.bit_generator.state = extra["sample_rng"]
        if "torch_rng" in extra:
            torch.set_rng_state(extra["torch_rng"])
    elif init_from is not None:
        torch.manual_seed(config.seed)
        model = load_checkpoint(init_from, vcfg, map_location="cpu").model
        started_from = str(init_from)
    else:
        torch.manual_seed(config.seed)
        model = FactorisedValueNet(vcfg)
    warm = config.warm_start
    learner = Learner(model, lr=config.lr, weight_decay=config.weight_decay, loss=config.loss,
                      grad_clip=config.grad_clip, device=device, margin_weight=warm.margin_weight,
                      margin=warm.margin, margin_radius=warm.margin_radius_px)
    if optimizer_state is not None:
        learner.optimizer.load_state_dict(optimizer_state)
        for g in learner.optimizer.param_groups:  # lr and weight decay may change on resume
            g["lr"], g["weight_decay"] = config.lr, config.weight_decay
    view_shape = (vcfg.in_channels, vcfg.resolution, vcfg.resolution)
    replay = ReplayBuffer(out / "replay", view_shape, capacity=config.replay.capacity,
                          shard_size=config.replay.shard_size, dtype=config.replay.dtype, count=replay_count,
                          cache_shards=config.replay.cache_shards)
    dump_train_config(config, out / "config.yaml")
    curve = _Curve(out / CURVE_NAME, counters.episodes)

    def save() -> None:
        replay.flush()
        save_checkpoint(ckpt, learner.model, learner.optimizer, extra={
            "kind": TRAINING_KIND, "training_version": TRAINING_VERSION,
            "train_config": config.model_dump(mode="json"), "counters": counters.plain(),
            "replay": {"dir": "replay", "count": replay.count},
            "sample_rng": sample_rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            **({"init_from": started_from} if started_from else {}),
        })

    n_workers = config.workers if workers is None else workers
    pool = _Pool(config, n_workers, ray_address)
    start = time.monotonic()
    wall0 = counters.wall_s
    done_here = 0
    last_loss = float("nan")
    interrupted = False
    in_flight: dict[Any, tuple[int, Any]] = {}

    def may_dispatch() -> bool:
        if counters.next_episode >= config.episodes:
            return False
        if max_episodes is not None and done_here + len(in_flight) >= max_episodes:
            return False
        return time_limit_s is None or time.monotonic() - start < time_limit_s

    def count_steps(ran: Sequence[Transition], expert: bool) -> None:
        counters.steps += len(ran)
        if expert:
            counters.expert_steps += len(ran)
        else:
            counters.policy_steps += len(ran)

    def take(stats: EpisodeStats) -> None:
        nonlocal last_loss, done_here
        if pool.local is not None:
            pool.local.sink = []  # these transitions are now the episode's, not partial
        replay.extend(stats.transitions)
        count_steps(stats.executed, stats.source == "expert")
        counters.episodes += 1
        done_here += 1
        losses = []
        if len(replay) >= config.replay.min_size:
            for _ in range(int(math.ceil(len(stats.transitions) * config.updates_per_step))):
                losses.append(learner.update(replay.sample(config.batch_size, sample_rng)))
                counters.updates += 1
        if losses:
            last_loss = float(np.mean(losses))
        counters.wall_s = wall0 + time.monotonic() - start
        eval_iou = float("nan")
        if config.eval.every and counters.episodes % config.eval.every == 0:
            save()
            eval_iou = evaluate_checkpoint(ckpt, config.eval.tasks, n=config.eval.n, steps=config.eval.steps,
                                           category=config.category)
        elif counters.episodes % config.checkpoint_every == 0:
            save()
        row = {"episodes": counters.episodes, "steps": counters.steps, "updates": counters.updates,
               "source": stats.source, "eps_primitive": stats.epsilon[0], "eps_params": stats.epsilon[1],
               "loss": float(np.mean(losses)) if losses else float("nan"), "mean_delta_ca": stats.mean_delta_ca,
               "start_iou": stats.start_iou, "final_iou": stats.final_iou, "eval_iou": eval_iou,
               "replay": len(replay), "wall_s": counters.wall_s}
        curve.append(row)
        if progress:
            _progress(row, config.episodes, stats)

    with sigterm_as_ctrl_c():  # after Ray started (it sets its own)
        try:
            if pool.local is not None:
                pool.local.set_model(learner.model)
                while may_dispatch():
                    ep = counters.next_episode
                    expert = ep < config.warm_start.episodes
                    eps = (0.0, 0.0) if expert else config.exploration.epsilons(counters.policy_steps)
                    counters.next_episode += 1
                    stats = pool.local.run(ep, eps, expert)
                    take(stats)
                    pool.local.set_model(learner.model)  # rebuild the fused inference copy
            else:
                ray = pool.ray
                weights = ray.put(learner.cpu_state())
                idle = list(pool.actors)
                while True:
                    while idle and may_dispatch():
                        actor = idle.pop()
                        ep = counters.next_episode
                        expert = ep < config.warm_start.episodes
                        eps = (0.0, 0.0) if expert else config.exploration.epsilons(counters.policy_steps)
                        counters.next_episode += 1
                        in_flight[actor.run.remote(ep, eps, expert, weights)] = (ep, actor)
                    if not in_flight:
                        break
                    ready, _ = ray.wait(list(in_flight), num_returns=1)
                    _, actor = in_flight.pop(ready[0])
                    take(ray.get(ready[0]))
                    weights = ray.put(learner.cpu_state())
                    idle.append(actor)
        except KeyboardInterrupt:
            interrupted = True
            if pool.local is not None and pool.local.sink:
                # The interrupted episode's finished steps: kept, the episode not counted.
                partial = list(pool.local.sink)
                replay.extend(partial)
                count_steps(executed(partial), any(t.source == "expert" for t in partial))
            for ref in in_flight:
                try:
                    pool.ray.cancel(ref, force=True)
                except Exception:  # already finished or gone
                    pass
        finally:
            counters.wall_s = wall0 + time.monotonic() - start
            save()
            pool.close()
    return {"checkpoint": str(ckpt), "curve": str(out / CURVE_NAME), "interrupted": interrupted,
            "episodes": counters.episodes, "steps": counters.steps, "policy_steps": counters.policy_steps,
            "expert_steps": counters.expert_steps, "updates": counters.updates, "replay": len(replay),
            "loss": last_loss, "wall_s": counters.wall_s, "episodes_this_run": done_here,
            "device": str(device)}


def evaluate_checkpoint(checkpoint: str | os.PathLike[str], tasks: str | None, *, n: int = 4, steps: int = 10,
                        category: str = "shirt", workers: int = 0) -> float:
    """Mean final IoU of the checkpoint's policy on the first ``n`` tasks (``funnels eval``'s runner)."""
    from funnels.skills import evaluate

    results = evaluate.evaluate_funnel(str(tasks), n=n, workers=workers, progress=False,
                                       policy={"value_maps": {"checkpoint": str(Path(checkpoint).resolve())}},
                                       steps=steps, backend={"category": category})
    ious = [r.final()["iou"] for r in results if r.history]
    return float(np.mean(ious)) if ious else float("nan")


class _Curve:
    """The training curve CSV; on resume, rows after the checkpoint's episode are dropped."""

    def __init__(self, path: Path, episodes: int) -> None:
        self.path = path
        rows: list[dict[str, str]] = []
        if path.is_file():
            with path.open(newline="") as fh:
                rows = [r for r in csv.DictReader(fh) if int(r.get("episodes") or 0) <= episodes]
        with path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=CURVE_COLUMNS)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in CURVE_COLUMNS} for r in rows)

    def append(self, row: Mapping[str, Any]) -> None:
        with self.path.open("a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=CURVE_COLUMNS)
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def _progress(row: Mapping[str, Any], total: int, stats: EpisodeStats) -> None:
    line = (f"episode {row['episodes']}/{total} [{stats.source}]  steps {row['steps']}  "
            f"loss {row['loss']:.4f}  dR_CA {stats.mean_delta_ca:+.3f}  IoU {stats.start_iou:.2f}->"
            f"{stats.final_iou:.2f}  eps {row['eps_primitive']:.2f}/{row['eps_params']:.2f}  "
            f"replay {row['replay']}  {stats.wall_s:.0f} s/ep  {row['wall_s']:.0f} s")
    if stats.error:
        line += f"  ({stats.error[:80]})"
    print(line, file=sys.stderr, flush=True)


def copy_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
    """Copy a training checkpoint (e.g. to ship it); it stays resumable and loadable as a policy."""
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst


# ============================================================================ entry
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m funnels.skills.policies.training``: what ``funnels train funnel`` runs.

    Exit codes: 0 done (or the time/episode limit reached), 2 bad config or a checkpoint
    that does not fit, 130 interrupted (a resumable checkpoint was saved).
    """
    import argparse
    import json

    from funnels.behaviours.cli import seed_arg
    from funnels.behaviours.errors import TreeError

    ap = argparse.ArgumentParser(prog="funnels train funnel", description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, help="training config YAML (default: the paper's values)")
    ap.add_argument("--out", type=Path, required=True, help="run directory (checkpoint, curve, replay)")
    ap.add_argument("--workers", type=int, help="parallel sim workers on Ray; 0: in this process")
    ap.add_argument("--ray-address", help="join this Ray cluster (default: a local Ray)")
    ap.add_argument("--episodes", type=int, help="override the config's total episodes")
    ap.add_argument("--seed", type=seed_arg, help="override the config's seed (which shirts, which draws)")
    ap.add_argument("--max-episodes", type=int, help="stop after this many episodes in this call")
    ap.add_argument("--time-limit", type=float, help="stop dispatching episodes after this many seconds")
    ap.add_argument("--no-resume", action="store_true", help="refuse to continue an existing checkpoint")
    ap.add_argument("--init-from", type=Path, metavar="CHECKPOINT",
                    help="a new run starts from this checkpoint's weights (fresh optimiser, replay and counters)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    args = ap.parse_args(argv)
    overrides = {k: v for k, v in (("episodes", args.episodes), ("seed", args.seed)) if v is not None}
    try:
        config = load_train_config(args.config, overrides) if args.config else TrainConfig(**overrides)
        summary = train(config, args.out, resume=not args.no_resume, ray_address=args.ray_address,
                        progress=not args.quiet, workers=args.workers, max_episodes=args.max_episodes,
                        time_limit_s=args.time_limit, init_from=args.init_from)
    except TreeError as exc:
        print(exc, file=sys.stderr)
        return 2
    except (CheckpointError, TrainingError, ValidationError, RayJoinError) as exc:
        print(f"funnels train funnel: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 130 if summary["interrupted"] else 0


@contextlib.contextmanager
def sigterm_as_ctrl_c() -> Iterator[None]:
    """SIGTERM (a scheduler's or `kill`'s stop; a background job ignores Ctrl-C's SIGINT)
    raises KeyboardInterrupt, so training saves its checkpoint as on Ctrl-C instead of
    losing the episodes since the last one. Enter it after Ray starts: ``ray.init``
    installs a SIGTERM handler of its own in the driver (measured: it killed the run)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signals are the main thread's
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    # Run the installed module's main, so Ray ships Collector by reference, not __main__'s copy.
    from funnels.skills.policies import training as _installed

    sys.exit(_installed.main())
