"""Training the funnel policy: a tiny end-to-end run, resume, replay, refusals, Ctrl-C.

The sim tests share one tiny run (a compact net on 4 x 2 views of 32 px, 64 px images, a
240-vertex shirt, cheap settles, two pre-generated tasks, episodes of 1 action) so the
whole file stays well under two minutes on 2 cores. Everything runs in process
(``workers=0``): Ray takes longer to start than this file takes to run.
"""

from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from funnels.behaviours.errors import TreeError
from funnels.perception.views import ViewSpec
from funnels.robots.base import DualPickPlace, Fling, MotionStatus, Observation, PickPlace, Pose2D
from funnels.robots.sim.camera import CameraConfig, make_camera
from funnels.skills.policies import training
from funnels.skills.policies.replay import ReplayBuffer, ReplayError, Transition
from funnels.skills.policies.training import (
    Learner,
    TrainConfig,
    TrainingError,
    expert_choice,
    load_train_config,
    nearest_selection,
    train,
)
from funnels.skills.policies.value_maps import (
    CheckpointError,
    FactorisedValueNet,
    Selection,
    ValueMapConfig,
    ValueMapPolicy,
    combine,
    decode_action,
    load_checkpoint,
    static_valid_masks,
)

ROOT = Path(__file__).resolve().parents[1]
TINY_POLICY = dict(variant="compact", resolution=32, rotations=[-90.0, 0.0, 90.0, 180.0], scales=[1.0, 2.0],
                   search="full")


def tiny_config(tasks: Path, **overrides) -> TrainConfig:
    base = dict(policy=TINY_POLICY, episodes=3, steps_per_episode=1, tasks=str(tasks),
                sim=dict(image_size=64, vertex_budget=240, settle={"max_time": 0.3}),
                replay=dict(min_size=1, shard_size=3), batch_size=4, updates_per_step=2, lr=1e-3,
                workers=0, checkpoint_every=1, threads=2, seed=3)
    return TrainConfig(**{**base, **overrides})


@pytest.fixture(scope="module")
def tasks(tmp_path_factory) -> Path:
    from funnels.robots.sim.tasks import GenerationConfig, make_task, save_tasks
    from funnels.robots.sim.world import SimWorld

    cheap = GenerationConfig(settle_time=0.3, min_settle=0.1, lift_range=(0.5, 0.7), hang_time=0.05)
    world = SimWorld()
    try:
        made = [make_task("shirt", "hard", i, i, world=world, vertex_budget=240, gen=cheap) for i in (0, 1)]
    finally:
        world.close()
    return save_tasks(made, tmp_path_factory.mktemp("tasks") / "tasks.npz")


@pytest.fixture(scope="module")
def run(tasks, tmp_path_factory) -> tuple[Path, dict, dict]:
    """Two episodes, then a resume that runs the third: (out_dir, first summary, second)."""
    out = tmp_path_factory.mktemp("run")
    first = train(tiny_config(tasks), out, max_episodes=2, progress=False)
    second = train(tiny_config(tasks), out, progress=False)
    return out, first, second


# ------------------------------------------------------------------------ end to end
@pytest.mark.slow
def test_tiny_run_writes_a_checkpoint_and_resumes_with_counters_continuing(run, tasks) -> None:
    out, first, second = run
    assert not first["interrupted"] and first["episodes"] == 2 and first["episodes_this_run"] == 2
    assert second["episodes"] == 3 and second["episodes_this_run"] == 1
    assert second["steps"] >= first["steps"] and second["updates"] >= first["updates"]
    assert first["steps"] + second["steps"] > 0, "no action succeeded in three episodes"
    loaded = load_checkpoint(out / "checkpoint.pt", tiny_config(tasks).value_map_config())
    counters = loaded.extra["counters"]
    assert counters["episodes"] == 3 and counters["next_episode"] == 3
    assert counters["steps"] == second["steps"] and counters["updates"] == second["updates"]
    assert loaded.extra["replay"]["count"] == second["replay"] == second["steps"]
    assert loaded.extra["train_config"]["policy"]["resolution"] == 32
    assert loaded.metadata["category"] == "shirt" and loaded.metadata["views"]["resolution"] == 32
    assert loaded.optimizer_state is not None
    # The curve has one row per episode, the resumed one continuing the count.
    with (out / "curve.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["episodes"]) for r in rows] == [1, 2, 3]
    assert set(training.CURVE_COLUMNS) <= set(rows[0])
    # The checkpoint acts as a policy, and train() on a finished run does nothing.
    assert isinstance(ValueMapPolicy(checkpoint=out / "checkpoint.pt"), ValueMapPolicy)
    again = train(tiny_config(tasks), out, progress=False)
    assert again["episodes_this_run"] == 0 and again["episodes"] == 3


@pytest.mark.slow
def test_loss_on_a_fixed_batch_goes_down(run, tasks) -> None:
    out, _, second = run
    cfg = tiny_config(tasks)
    vcfg = cfg.value_map_config()
    buf = ReplayBuffer(out / "replay", (vcfg.in_channels, 32, 32), count=second["replay"])
    assert len(buf) > 0
    batch = buf.get(np.arange(len(buf)) % len(buf))
    torch.manual_seed(0)
    learner = Learner(FactorisedValueNet(vcfg), lr=1e-3, loss="mse")
    losses = [learner.update(batch) for _ in range(12)]
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.slow
def test_ctrl_c_mid_training_leaves_a_loadable_resumable_checkpoint(tasks, tmp_path, monkeypatch) -> None:
    real = training.run_motion
    calls = {"n": 0}

    def interrupted(backend, action, max_polls=100_000):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(backend, action, max_polls)

    monkeypatch.setattr(training, "run_motion", interrupted)
    cfg = tiny_config(tasks, episodes=2, steps_per_episode=2)  # interrupted after its first action
    summary = train(cfg, tmp_path, progress=False)
    assert summary["interrupted"] and summary["episodes"] == 0
    loaded = load_checkpoint(tmp_path / "checkpoint.pt", cfg.value_map_config())
    # The one finished action of the interrupted episode was kept.
    assert loaded.extra["replay"]["count"] == summary["steps"] == loaded.extra["counters"]["steps"]
    assert summary["steps"] in (0, 1)
    monkeypatch.setattr(training, "run_motion", real)
    resumed = train(cfg, tmp_path, progress=False, max_episodes=1)
    assert resumed["episodes"] == 1 and resumed["steps"] >= summary["steps"]


def test_sigterm_stops_training_as_ctrl_c_does() -> None:
    """A scheduler's stop (or `kill`; a background job ignores SIGINT) reaches training as
    Ctrl-C does, so it saves its checkpoint (train's KeyboardInterrupt path, tested above)
    instead of dying with the episodes since the last checkpoint; the handler before it
    (Ray's, in a real run) is back afterwards."""
    import os
    import signal
    import time

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with training.sigterm_as_ctrl_c():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
    assert signal.getsignal(signal.SIGTERM) == before



@pytest.mark.slow
def test_init_from_starts_a_new_run_from_a_checkpoints_weights(run, tasks, tmp_path) -> None:
    """``--init-from``: more training on top of a shipped policy, whose replay buffer is
    not shipped: the new run starts from its weights with its own counters and replay,
    says so in its checkpoints, and resumes as any run does."""
    out, _, _ = run
    source = load_checkpoint(out / "checkpoint.pt", tiny_config(tasks).value_map_config())
    cfg = tiny_config(tasks, seed=4)  # another seed: other episodes than the source's
    started = train(cfg, tmp_path, progress=False, max_episodes=0, init_from=out / "checkpoint.pt")
    assert started["episodes"] == 0 and started["replay"] == 0
    first = load_checkpoint(tmp_path / "checkpoint.pt", cfg.value_map_config())
    for name, tensor in source.model.state_dict().items():
        assert torch.equal(first.model.state_dict()[name], tensor), name
    assert first.extra["init_from"] == str(out / "checkpoint.pt")
    assert first.extra["counters"]["episodes"] == 0
    resumed = train(cfg, tmp_path, progress=False, max_episodes=1, init_from=out / "checkpoint.pt")
    assert resumed["episodes"] == 1  # resumed its own checkpoint, not started again
    assert load_checkpoint(tmp_path / "checkpoint.pt").extra["init_from"] == str(out / "checkpoint.pt")
    # Weights that do not fit the config's network and views are refused, naming the field.
    views = dict(TINY_POLICY, rotations=[0.0, 180.0])
    with pytest.raises(CheckpointError, match=r"views\.rotations: expected \[0\.0, 180\.0\], found"):
        train(tiny_config(tasks, policy=views), tmp_path / "other", progress=False,
              init_from=out / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="no such file"):
        train(cfg, tmp_path / "missing", progress=False, init_from=tmp_path / "nope.pt")

# -------------------------------------------------------------------------- refusals
@pytest.mark.slow
def test_mismatched_or_corrupt_checkpoints_are_refused(run, tasks, tmp_path) -> None:
    out, _, _ = run

    def fresh_copy(name: str) -> Path:
        d = tmp_path / name
        d.mkdir()
        shutil.copy(out / "checkpoint.pt", d / "checkpoint.pt")
        return d

    views = dict(TINY_POLICY, rotations=[0.0, 180.0])
    with pytest.raises(CheckpointError, match=r"views\.rotations: expected \[0\.0, 180\.0\], found"):
        train(tiny_config(tasks, policy=views), fresh_copy("views"), progress=False)
    with pytest.raises(CheckpointError, match=r"category: expected 'pants', found 'shirt'"):
        train(tiny_config(tasks, category="pants"), fresh_copy("category"), progress=False)
    with pytest.raises(TrainingError, match=r"delta_reward_scale: checkpoint 0\.072, config 0\.1"):
        train(tiny_config(tasks, delta_reward_scale=0.1), fresh_copy("scale"), progress=False)
    with pytest.raises(TrainingError, match="exists; resume it"):
        train(tiny_config(tasks), fresh_copy("no_resume"), resume=False, progress=False)
    bad = tmp_path / "corrupt"
    bad.mkdir()
    data = (out / "checkpoint.pt").read_bytes()
    (bad / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="is not a readable checkpoint"):
        train(tiny_config(tasks), bad, progress=False)
    (bad / "checkpoint.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="is not a readable checkpoint"):
        train(tiny_config(tasks), bad, progress=False)


# ---------------------------------------------------------------------------- replay
def _transition(rng: np.random.Generator, i: int, shape=(5, 8, 8)) -> Transition:
    return Transition(view=rng.random(shape, dtype=np.float32), primitive=i % 2, row=i % 8, col=(3 * i) % 8,
                      target=(0.1 * i, -0.2 * i), delta_ca=0.05 * i, delta_unf=0.01 * i, episode=i // 3,
                      step=i % 3, source=("explore", "greedy", "expert")[i % 3], view_index=i)


def test_replay_buffer_round_trips_truncates_and_trims(tmp_path) -> None:
    rng = np.random.default_rng(0)
    ts = [_transition(rng, i) for i in range(10)]
    buf = ReplayBuffer(tmp_path / "r", (5, 8, 8), shard_size=4, dtype="float32")
    buf.extend(ts)
    assert len(buf) == 10 and buf.count == 8  # two full shards written, two pending
    buf.flush()
    again = ReplayBuffer(tmp_path / "r", (5, 8, 8), shard_size=4, dtype="float32")
    assert len(again) == 10 and again.count == 10
    b = again.get(range(10))
    np.testing.assert_array_equal(b.views, np.stack([t.view for t in ts]))
    np.testing.assert_array_equal(b.primitive, [t.primitive for t in ts])
    np.testing.assert_array_equal(b.row, [t.row for t in ts])
    np.testing.assert_array_equal(b.col, [t.col for t in ts])
    np.testing.assert_allclose(b.target, [t.target for t in ts], rtol=1e-6)
    np.testing.assert_array_equal(b.extra["source"], [i % 3 for i in range(10)])
    assert len(again.sample(32, np.random.default_rng(1))) == 32
    # Reopening at a checkpoint's position drops what came after it.
    cut = ReplayBuffer(tmp_path / "r", (5, 8, 8), shard_size=4, dtype="float32", count=6)
    assert len(cut) == 6 and cut.count == 6
    np.testing.assert_array_equal(cut.get(range(6)).views, np.stack([t.view for t in ts[:6]]))
    with pytest.raises(ReplayError, match="expects 9"):
        ReplayBuffer(tmp_path / "r", (5, 8, 8), dtype="float32", count=9)
    with pytest.raises(ReplayError, match=r"view_shape: expected \[5, 16, 16\], found \[5, 8, 8\]"):
        ReplayBuffer(tmp_path / "r", (5, 16, 16), dtype="float32")
    # float16 storage: close, not exact; capacity drops whole old shards.
    small = ReplayBuffer(tmp_path / "s", (5, 8, 8), shard_size=2, capacity=4)
    small.extend(ts)
    small.flush()
    assert 4 <= len(small) <= 6 and small.count == 10
    kept = small.get(range(len(small)))
    np.testing.assert_allclose(kept.views, np.stack([t.view for t in ts[10 - len(small):]]), atol=1e-3)
    assert len(list((tmp_path / "s").glob("shard_*.npz"))) == len(small) // 2


# ---------------------------------------------------------------------- warm start map
def _synthetic_obs(size: int = 128) -> Observation:
    cam = make_camera(CameraConfig(), size)
    rgb = np.full((size, size, 3), (72, 84, 96), np.uint8)
    mask = np.zeros((size, size), bool)
    mask[40:90, 30:100] = True
    rgb[mask] = (226, 112, 54)
    depth = np.full((size, size), 2.0, np.float32)
    truth = {"mask": mask, "goal_pose": (0.0, 0.0, 0.0)}
    return Observation(rgb=rgb, depth=depth, camera=cam, time=0.0, truth=truth)


def _synthetic_views() -> tuple[Observation, ValueMapConfig, ValueMapPolicy, Any, np.ndarray]:
    """The synthetic view, the compact policy's config, policy, view stack and valid pixels."""
    obs = _synthetic_obs()
    cfg = ValueMapConfig.compact(search="full")
    policy = ValueMapPolicy(cfg)
    mask = obs.truth["mask"]
    stack = policy.build_views(obs, None, mask)
    return obs, cfg, policy, stack, static_valid_masks(stack.lookup(mask), stack.rotations + stack.base_angle, cfg)


@pytest.mark.parametrize("primitive", ["fling", "pick_place"])
def test_expert_actions_map_back_to_the_pixel_that_decodes_to_them(primitive: str) -> None:
    obs, cfg, policy, stack, valid = _synthetic_views()
    p = ("fling", "pick_place").index(primitive)
    rng = np.random.default_rng(4)
    for _ in range(5):
        k, r, c = (int(x) for x in rng.choice(np.argwhere(valid[p])))
        sel = Selection(primitive, k, r, c, 0.0)
        action = decode_action(sel, stack, obs, cfg)
        assert isinstance(action, Fling if p == 0 else PickPlace)
        found, err = nearest_selection(action, stack, obs, cfg, valid)
        assert err < 1.0 and found.primitive == primitive
        if found.view == k:
            assert (found.row, found.col) == (r, c)
        # Either way the found pixel decodes to the same points (a fling at +-90 deg has
        # a twin with the grasps swapped).
        again = decode_action(found, stack, obs, cfg)
        pts = lambda a: np.array([a.left, a.right] if p == 0 else [a.pick, a.place])[:, :2]  # noqa: E731
        d = np.abs(np.sort(pts(again), axis=0) - np.sort(pts(action), axis=0)).max()
        assert d < 0.01, d


def test_training_choices_decode_aligned_flings_at_the_episode_target() -> None:
    """With fling_place: target, the flings a training episode runs (explored or greedy)
    are laid at the episode's goal pose, not at the table centre."""
    obs = _synthetic_obs()
    cfg = ValueMapConfig.compact(search="full", fling_place="target", fling_place_offset=0.1)
    policy = ValueMapPolicy(cfg)
    target = Pose2D(0.05, -0.02, 0.3)
    top = np.array([-math.sin(0.3), math.cos(0.3)])
    rng = np.random.default_rng(0)
    flings = [c.action for c in (training.choose_action(policy, obs, target, (1.0, 1.0), rng) for _ in range(12))
              if isinstance(c.action, Fling)]
    assert flings
    for f in flings:
        np.testing.assert_allclose(f.place, np.array([0.05, -0.02]) - 0.1 * top, atol=1e-12)
        np.testing.assert_allclose(f.direction, top, atol=1e-12)


def test_a_refused_mapped_expert_action_is_mapped_elsewhere_the_next_time() -> None:
    """The expert is told the *mapped* actions it was refused, not its own, so it proposes
    the same action again; the pixels refused on this cloth are left out of the mapping,
    so the warm start tries another pixel rather than the refused one until the episode
    ends (as it did: whole episodes of 6 refusals)."""
    obs, cfg, policy, stack, valid = _synthetic_views()
    k, r, c = (int(x) for x in np.argwhere(valid[1])[len(np.argwhere(valid[1])) // 2])
    same = decode_action(Selection("pick_place", k, r, c, 0.0), stack, obs, cfg)

    class Stubborn:
        def act(self, obs, target, **kwargs):
            self.feasible = kwargs.get("feasible")
            return same

    first = expert_choice(Stubborn(), policy, obs, None)
    again = expert_choice(Stubborn(), policy, obs, None, refused=[first.action])
    assert again.selection.key == first.selection.key  # what the expert alone would do
    other = expert_choice(Stubborn(), policy, obs, None, refused=[first.action], exclude={first.selection.key})
    assert other.selection.key != first.selection.key and other.map_error < 3.0  # a neighbour, nearly as close
    # With the backend's dry run, a mapped action it would refuse is not offered at all.
    checked = []

    def feasible(action):
        checked.append(action)
        return "PickPlace is infeasible: out of reach" if action == first.action else None

    expert = Stubborn()
    dry = expert_choice(expert, policy, obs, None, feasible=feasible)
    assert dry.selection.key != first.selection.key and checked[0] == first.action and len(checked) == 2
    assert expert.feasible is feasible  # the expert chooses among its own candidates with it too
    hopeless = expert_choice(Stubborn(), policy, obs, None, feasible=lambda action: "infeasible")
    assert len({hopeless.selection.key, first.selection.key}) == 2  # the last tried goes, to be refused


class _DragThenPickPlace:
    """A scripted expert: a recentring drag (no policy pixel expresses it), then a pick&place."""

    def __init__(self) -> None:
        self.calls = 0

    def act(self, obs, target, **_):
        self.calls += 1
        v = np.asarray(obs.truth["vertices"])
        centre = v.mean(axis=0)
        near = lambda dx: tuple(v[np.linalg.norm(v[:, :2] - centre[:2] - (dx, 0.0), axis=1).argmin()])  # noqa: E731
        if self.calls == 1:
            left, right = near(-0.12), near(0.12)  # far enough apart for the two arms
            shift = lambda p: (p[0], p[1] - 0.03, p[2])  # noqa: E731
            return DualPickPlace(left=(left, shift(left)), right=(right, shift(right)))
        pick = near(0.04)
        return PickPlace(pick=pick, place=(pick[0] + 0.04, pick[1], pick[2]))


class _FlatClothBackend:
    """The flat shirt at its goal, and every action succeeds at once: no physics, the
    episode's bookkeeping only."""

    def __init__(self, size: int = 128) -> None:
        from funnels.perception.goal import rasterize_mask
        from funnels.robots.sim.garments import make_garment

        g = make_garment("shirt", 0)
        cam = make_camera(CameraConfig(), size)
        mask = rasterize_mask(cam, g.vertices, g.triangles).astype(bool)
        rgb = np.full((size, size, 3), (72, 84, 96), np.uint8)
        rgb[mask] = (226, 112, 54)
        truth = {"mask": mask, "vertices": g.vertices, "goal_vertices": g.vertices, "goal_pose": (0.0, 0.0, 0.0),
                 "triangles": g.triangles}
        self.obs = Observation(rgb=rgb, depth=np.full((size, size), 2.0, np.float32), camera=cam, time=0.0,
                               truth=truth)
        self.started: list = []

    def observe(self) -> Observation:
        return self.obs

    def start(self, action):
        self.started.append(action)
        return SimpleNamespace(poll=lambda: MotionStatus.SUCCESS)


def test_a_warm_start_episode_runs_the_experts_recentring_drag_and_goes_on() -> None:
    backend = _FlatClothBackend()
    policy = ValueMapPolicy(ValueMapConfig.compact(search="full"))
    asked: list[str] = []

    def choose(*args, execute, **kw):  # a bench's variant of the expert's choice (bench/mapped_expert.py)
        asked.append(execute)
        return training.expert_choice(*args, execute=execute, **kw)

    stats = training.collect_episode(backend, policy, (0.0, 0.0), steps=2, expert=_DragThenPickPlace(),
                                     choose_expert=choose)
    assert asked == ["mapped", "mapped"]
    assert stats.error == "" and stats.refusals == 0, stats.error
    assert [type(a).__name__ for a in backend.started] == ["DualPickPlace", "PickPlace"]  # the drag ran as it was
    assert stats.unmapped == 1  # and taught nothing
    assert [(t.step, t.primitive, t.source) for t in stats.transitions] == [(1, 1, "expert")]


class _RefusesFirst(_FlatClothBackend):
    """Refuses its first action as a blow-up would (the cloth restored), then succeeds."""

    def start(self, action):
        self.started.append(action)
        if len(self.started) == 1:
            return SimpleNamespace(poll=lambda: MotionStatus.FAILURE, reason="PickPlace: the cloth blew up")
        return SimpleNamespace(poll=lambda: MotionStatus.SUCCESS)


@pytest.mark.parametrize("refusal_target", [None, -1.0])
def test_refused_actions_are_stored_with_the_refusal_target_when_asked(refusal_target) -> None:
    backend = _RefusesFirst()
    policy = ValueMapPolicy(ValueMapConfig.compact(search="full"))
    stats = training.collect_episode(backend, policy, (0.0, 0.0), steps=2, refusal_target=refusal_target)
    assert stats.error == "" and stats.refusals == 1 and len(backend.started) == 3
    assert [t.source for t in stats.executed] == ["greedy", "greedy"]  # two steps ran
    assert len(stats.step_ious) == 2 and stats.step_ious[-1] == stats.final_iou  # one per executed action
    refused = [t for t in stats.transitions if t.source == "refused"]
    if refusal_target is None:
        assert refused == []  # the paper's loop: a refusal teaches nothing
    else:
        assert len(refused) == 1 and refused[0].target == (-1.0, -1.0) and refused[0].step == 0
        assert stats.transitions[0] is refused[0]  # stored where it happened
        assert math.isfinite(stats.mean_delta_ca)  # over the executed actions only


@pytest.mark.parametrize("max_map_error_px, stored", [(1e-6, []), (1e6, ["refused", "expert"])])
def test_a_refused_expert_action_is_stored_only_where_its_pixel_stands_for_it(max_map_error_px, stored) -> None:
    """With ``execute: expert`` the expert's own action runs; a refusal, like a delta, is
    put on its nearest pixel only within ``max_map_error_px``."""
    backend = _RefusesFirst()
    expert = _DragThenPickPlace()
    expert.calls = 1  # its pick&places only
    policy = ValueMapPolicy(ValueMapConfig.compact(search="full"))
    stats = training.collect_episode(backend, policy, (0.0, 0.0), steps=1, expert=expert, expert_execute="expert",
                                     max_map_error_px=max_map_error_px, refusal_target=-1.0)
    assert stats.refusals == 1 and [t.source for t in stats.transitions] == stored


# ---------------------------------------------------------------------------- config
def test_config_file_holds_the_paper_defaults() -> None:
    cfg = load_train_config(ROOT / "configs" / "train_funnel.yaml")
    assert cfg == TrainConfig()
    assert (cfg.lr, cfg.loss, cfg.steps_per_episode, cfg.episodes) == (1e-4, "mse", 8, 12_500)
    assert (cfg.exploration.half_life_primitive, cfg.exploration.half_life_params) == (5000, 2500)
    v = cfg.value_map_config()
    assert len(v.rotations) * len(v.scales) == 96 and v.alpha == 0.6 and v.resolution == 128
    assert cfg.exploration.epsilons(5000) == (0.5, 0.25)
    shipped = load_train_config(ROOT / "skills" / "checkpoints" / "funnel_shirt.yaml")
    assert shipped.category == "shirt" and shipped.value_map_config().variant == "compact"
    # The fine-tuning example starts from stage 1 (base:) and changes what it says.
    stage2 = load_train_config(ROOT / "skills" / "checkpoints" / "funnel_shirt_stage2.yaml")
    differs = {k for k, v in stage2.model_dump().items() if v != shipped.model_dump()[k]}
    assert differs <= {"episodes", "warm_start", "seed"}, differs
    assert stage2.value_map_config() == shipped.value_map_config()


def test_a_config_starts_from_its_base_and_errors_name_the_file_they_are_in(tmp_path) -> None:
    (tmp_path / "stage1.yaml").write_text("category: shirt\nepisodes: 10\nlr: 0.001\n"
                                          "policy:\n  variant: compact\n  alpha: 0.5\n"
                                          "exploration: {start: 0.5, minimum: 0.1}\n")
    (tmp_path / "more").mkdir()
    child = tmp_path / "more" / "stage2.yaml"
    child.write_text("base: ../stage1.yaml\nepisodes: 20\nexploration: {start: 0.3}\nseed: 4\n")
    cfg = load_train_config(child)
    assert (cfg.episodes, cfg.seed, cfg.lr) == (20, 4, 0.001)
    assert (cfg.exploration.start, cfg.exploration.minimum) == (0.3, 0.1)  # mappings merge key by key
    assert cfg.value_map_config().alpha == 0.5
    assert load_train_config(child, {"seed": 9}).seed == 9  # the command line's --seed
    child.write_text("base: ../stage1.yaml\nlr: -1\n")
    with pytest.raises(TreeError, match=r"stage2\.yaml:2:5: 'lr'"):
        load_train_config(child)
    (tmp_path / "stage1.yaml").write_text("category: shirt\npolicy:\n  variant: compact\n  alpha: 2\n")
    with pytest.raises(TreeError, match=r"stage1\.yaml:4:10: 'policy\.alpha'"):
        load_train_config(child)
    child.write_text("base: ../nowhere.yaml\n")
    with pytest.raises(TreeError, match=r"stage2\.yaml:1:7: 'base': no such file"):
        load_train_config(child)
    (tmp_path / "stage1.yaml").write_text("base: more/stage2.yaml\n")
    child.write_text("base: ../stage1.yaml\n")
    with pytest.raises(TreeError, match=r"a cycle"):
        load_train_config(child)


def test_a_config_device_is_checked_when_read_and_a_missing_gpu_when_training_starts(tmp_path) -> None:
    path = tmp_path / "gpu.yaml"
    path.write_text("category: shirt\ndevice: tpu9\n")
    with pytest.raises(TreeError, match=r"gpu\.yaml:2:9: 'device': expected auto, cpu, cuda or cuda:N, found 'tpu9'"):
        load_train_config(path)
    if not torch.cuda.is_available():
        path.write_text("category: shirt\ndevice: cuda\n")
        with pytest.raises(training.TrainingError, match="config device: device 'cuda': torch sees no GPU here"):
            training.train(load_train_config(path), tmp_path / "run")
        assert not (tmp_path / "run").exists()  # refused before anything was written


def test_config_errors_point_at_file_line_and_column(tmp_path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("category: shirt\nepisodes: 10\nlr: -1\npolicy:\n  variant: compact\n  alpha: 2\n")
    with pytest.raises(TreeError, match=r"bad\.yaml:6:10: 'policy\.alpha': Input should be less than or equal to 1"):
        load_train_config(path)
    path.write_text("policy:\n  variant: compact\n  resolution: 60\n")
    with pytest.raises(TreeError, match=r"bad\.yaml:2:3: 'policy': resolution 60 is not divisible by 16"):
        load_train_config(path)
    path.write_text("category: shirt\nepisodes: 10\nlr: -1\nsim: {image_sise: 64}\n")
    with pytest.raises(TreeError) as exc:
        load_train_config(path)
    text = str(exc.value)
    assert "bad.yaml:3:5: 'lr': Input should be greater than 0" in text
    assert "bad.yaml:4:6: 'sim': SimBackend has no setting 'image_sise'" in text
    path.write_text("category: socks\n")
    with pytest.raises(TreeError, match=r"bad\.yaml:1:11: 'category': unknown category 'socks'"):
        load_train_config(path)


def test_exploration_halves_at_its_half_lives() -> None:
    e = training.ExplorationConfig()
    assert e.epsilons(0) == (1.0, 1.0)
    p, a = e.epsilons(2500)
    assert p == pytest.approx(2 ** -0.5) and a == pytest.approx(0.5)
    assert training.ExplorationConfig(minimum=0.1).epsilons(10**6) == (0.1, 0.1)
    assert ViewSpec.paper() is not None  # the view spec the paper config builds on


# -------------------------------------------------------- warm start: DQfD's margin
def test_margin_loss_is_the_gap_to_the_best_other_pixel_plus_the_margin() -> None:
    from funnels.skills.policies.value_maps import margin_loss

    maps = torch.zeros(1, 2, 2, 8, 8)
    maps[0, :, 1, 3, 4] = 2.0  # the expert's pick&place pixel, both terms
    one = (torch.tensor([1]), torch.tensor([3]), torch.tensor([4]))
    # Ahead of every other pixel by more than the margin: no loss.
    assert float(margin_loss(maps, *one, alpha=0.6, margin=0.8)) == pytest.approx(0.0)
    # A fling pixel far away at 1.5 (combined): the loss is 1.5 + 0.8 - 2.0.
    maps[0, :, 0, 7, 0] = 1.5
    assert float(margin_loss(maps, *one, alpha=0.6, margin=0.8)) == pytest.approx(0.3)
    # A neighbour of the expert's pixel (same primitive, within the radius) gets no margin,
    # and a higher neighbour costs only what it is ahead by.
    maps[0, :, 0, 7, 0] = 0.0
    maps[0, :, 1, 4, 5] = 2.1
    assert float(margin_loss(maps, *one, alpha=0.6, margin=0.8, radius=2)) == pytest.approx(0.1)
    assert float(margin_loss(maps, *one, alpha=0.6, margin=0.8, radius=1)) == pytest.approx(0.9)
    # Each term counts by alpha: V_A alone at 1.0 on another pixel combines to 0.6.
    maps[0, :, 1, 4, 5] = 0.0
    maps[0, 1, 0, 0, 0] = 1.0
    assert float(margin_loss(maps, *one, alpha=0.6, margin=1.5)) == pytest.approx(0.1)


def test_the_margin_makes_a_few_demonstrations_the_argmax_of_their_views() -> None:
    """What the warm start needs from a handful of expert transitions: with the chosen-pixel
    loss alone the network fits their values, and its argmax lands elsewhere in a third to
    a half of the views (random views, 60 updates; 2 or 3 of 6, by the machine's float
    arithmetic); with DQfD's margin it lands on (or next to) the expert's pixel in each."""
    vcfg = ValueMapConfig.compact(**{k: v for k, v in TINY_POLICY.items() if k != "variant"})
    rng = np.random.default_rng(0)
    n, r = 6, vcfg.resolution
    views = rng.random((n, vcfg.in_channels, r, r)).astype(np.float32)
    from funnels.skills.policies.replay import Batch, SOURCES

    batch = Batch(views=views, primitive=rng.integers(0, 2, n), row=rng.integers(6, r - 6, n),
                  col=rng.integers(6, r - 6, n), target=rng.uniform(0.2, 1.0, (n, 2)).astype(np.float32),
                  extra={"source": np.full(n, SOURCES.index("expert"), np.int8)})

    def hits(margin_weight: float) -> int:
        torch.manual_seed(0)
        learner = Learner(FactorisedValueNet(vcfg), lr=3e-3, loss="smooth_l1", margin_weight=margin_weight)
        for _ in range(60):
            learner.update(batch)
        learner.model.eval()
        with torch.no_grad():
            comb = combine(learner.model(torch.from_numpy(views)), vcfg.alpha).numpy()  # (n, 2, R, R)
        best = [np.unravel_index(int(c.argmax()), c.shape) for c in comb]
        return sum(int(p == batch.primitive[i] and abs(rr - batch.row[i]) <= 2 and abs(cc - batch.col[i]) <= 2)
                   for i, (p, rr, cc) in enumerate(best))

    without, with_margin = hits(0.0), hits(1.0)
    # Measured: 6 with the margin; without, 3 on one machine and 4 on another (same seeds).
    assert with_margin >= n - 1 and without <= n - 2, (without, with_margin)
