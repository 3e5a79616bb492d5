"""Value-map policy: network shapes and training step, decoding, valid-pixel argmax,
coarse-to-fine search, checkpoints."""

from __future__ import annotations

import os

# Before torch loads (when this module is the first to import it): OpenMP's spinning
# threads collapse 2-thread runs on cores shared with other jobs (see bench/policy_speed.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import math  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from funnels.robots.base import CameraModel, Fling, Observation, PickPlace, Pose2D  # noqa: E402
from funnels.skills.policies import PolicySpecError, check_policy, make_policy  # noqa: E402
from funnels.skills.policies.value_maps import (  # noqa: E402
    PRIMITIVES,
    CheckpointError,
    FactorisedValueNet,
    Selection,
    ValueMapConfig,
    ValueMapPolicy,
    action_view_pixels,
    coarse_views,
    combine,
    decode_action,
    fuse_for_inference,
    lift_view_pixels,
    load_checkpoint,
    neighbour_views,
    save_checkpoint,
    select_action,
    static_valid_masks,
    value_loss,
)

torch.set_num_threads(2)
N, F_PX, HEIGHT = 480, 480.0, 1.0
CLOTH_DEPTH = 0.99  # a 1 cm thick garment
# A small view set keeps each act() well under a second on a busy 2-core machine.
FAST = dict(rotations=(-135.0, -90.0, -45.0, 0.0, 45.0, 90.0, 135.0, 180.0), scales=(1.0, 2.0))


def camera() -> CameraModel:
    """Top-down, 1 m above the table centre, f = 480 px, 480 x 480 (image up = table +y)."""
    k = np.array([[F_PX, 0, 240.0], [0, F_PX, 240.0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[2, 3] = HEIGHT
    return CameraModel(k, pose, N, N)


def tshirt_mask() -> np.ndarray:
    m = np.zeros((N, N), np.uint8)
    cv2.rectangle(m, (180, 200), (300, 340), 1, -1)  # body
    cv2.rectangle(m, (120, 200), (360, 250), 1, -1)  # sleeves
    return m.astype(bool)


def observation(mask: np.ndarray | None = None) -> Observation:
    mask = tshirt_mask() if mask is None else mask
    rgb = np.full((N, N, 3), (72, 84, 96), np.uint8)
    rgb[mask] = (226, 112, 54)
    depth = np.where(mask, CLOTH_DEPTH, HEIGHT).astype(np.float32)
    return Observation(rgb, depth, camera(), 0.0, truth={"mask": mask})


def table_point(rc: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Closed form for this camera: pixel (row, col) -> table (x, y, z) via its depth."""
    r, c = rc
    d = float(depth[int(round(r)), int(round(c))])
    return np.array([(c - 240.0) / F_PX * d, -(r - 240.0) / F_PX * d, HEIGHT - d])


def view_to_image(rc: np.ndarray, center_rc: np.ndarray, angle_deg: float, zoom: float, res: int) -> np.ndarray:
    """The documented view map, inverted by hand: p_img = c + R(a)^T (p_view - vc) / zoom."""
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])  # OpenCV's, on (x, y)
    vc = (res - 1) / 2.0
    xy = rot.T @ (np.array([rc[1], rc[0]]) - vc) / zoom
    return np.array([center_rc[0] + xy[1], center_rc[1] + xy[0]])


@pytest.fixture(scope="module")
def policy() -> ValueMapPolicy:
    return ValueMapPolicy(ValueMapConfig.compact(**FAST))


# ------------------------------------------------------------------------------ network
def test_compact_network_shapes_and_fusion() -> None:
    cfg = ValueMapConfig.compact()
    assert cfg.variant == "compact" and cfg.resolution == 64 and cfg.search == "coarse_to_fine"
    torch.manual_seed(0)
    net = FactorisedValueNet(cfg).eval()
    x = torch.rand(3, cfg.in_channels, 64, 64)
    with torch.inference_mode():
        out = net(x)
        fused = fuse_for_inference(net)(x)
    assert out.shape == (3, 2, 2, 64, 64)  # [view, term (C, A), primitive (fling, p&p), row, col]
    assert combine(out, 0.6).shape == (3, 2, 64, 64)
    torch.testing.assert_close(fused, out, atol=1e-5, rtol=1e-4)
    assert sum(p.numel() for p in net.parameters()) < 1_000_000


def test_paper_network_is_the_public_implementations_unet() -> None:
    cfg = ValueMapConfig.paper()
    assert cfg.variant == "paper" and len(cfg.rotations) * len(cfg.scales) == 96 and cfg.alpha == 0.6
    net = FactorisedValueNet(cfg).eval()
    widths = [lvl[3].out_channels for lvl in net.encoders["alignment"].levels]
    assert widths == [32, 64, 128, 256, 256]
    assert [u[3].out_channels for u in net.decoders["alignment_fling"].ups] == [128, 64, 32, 32]
    assert isinstance(net.encoders["canonicalization"].levels[0][1], torch.nn.BatchNorm2d)
    with torch.inference_mode():
        assert net(torch.rand(1, 5, 32, 32)).shape == (1, 2, 2, 32, 32)  # fully convolutional


def test_a_gradient_step_on_a_fixed_batch_lowers_the_loss() -> None:
    cfg = ValueMapConfig.compact()
    torch.manual_seed(0)
    net = FactorisedValueNet(cfg).train()
    g = torch.Generator().manual_seed(1)
    x = torch.rand(6, cfg.in_channels, 64, 64, generator=g)
    prim = torch.tensor([0, 1, 0, 1, 0, 1])
    rows, cols = torch.randint(8, 56, (6,), generator=g), torch.randint(8, 56, (6,), generator=g)
    targets = torch.randn(6, 2, generator=g)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(4):
        opt.zero_grad()
        loss = value_loss(net(x), prim, rows, cols, targets)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        final = value_loss(net(x), prim, rows, cols, targets).item()
    assert final < losses[0], losses + [final]
    assert value_loss(net(x), prim, rows, cols, targets, kind="mse").item() > 0


# ----------------------------------------------------------------------------- decoding
@pytest.mark.parametrize("target", [None, Pose2D(0.04, -0.03, 0.6)])
def test_decoded_actions_land_where_the_pixel_says(policy: ValueMapPolicy, target: Pose2D | None) -> None:
    obs = observation()
    cfg = policy.config
    stack = policy.build_views(obs, target, obs.truth["mask"])
    pose = target or Pose2D()
    center = np.array([240.0 - pose.y * F_PX, 240.0 + pose.x * F_PX])  # target pixel (row, col)
    w, place_dc = cfg.px(16), cfg.px(10)
    res = cfg.resolution
    for k in range(len(stack)):
        angle = stack.rotations[k] - math.degrees(pose.theta)  # the goal heading is undone
        assert stack.rotations[k] + stack.base_angle == pytest.approx(angle, abs=1e-9)
        zoom = stack.scales[k] * res / N
        row, col = 30, 29
        img = lambda rc: view_to_image(np.asarray(rc, float), center, angle, zoom, res)  # noqa: E731
        fling = decode_action(Selection("fling", k, row, col, 0.0), stack, obs, cfg)
        assert isinstance(fling, Fling)
        left, right = np.array(fling.left), np.array(fling.right)
        np.testing.assert_allclose(left, table_point(img((row, col - w)), obs.depth), atol=1e-9)
        np.testing.assert_allclose(right, table_point(img((row, col + w)), obs.depth), atol=1e-9)
        mid = table_point(img((row, col)), obs.depth)
        if left[2] == right[2] == mid[2]:  # same surface: the pixel is the grasp midpoint
            np.testing.assert_allclose((left + right) / 2, mid, atol=1e-9)
            d = HEIGHT - left[2]
            assert np.linalg.norm(right - left) == pytest.approx(2 * w / zoom * d / F_PX, rel=1e-9)
        a = math.radians(angle)
        # Perpendicular to the grasp line, on the side of the view's up; exactly the view's
        # up when both grasps lie at one height (perspective skews the line otherwise).
        exact = 1e-9 if left[2] == right[2] else 5e-3
        np.testing.assert_allclose(np.dot(fling.direction, (right - left)[:2]), 0.0, atol=1e-12)
        np.testing.assert_allclose(fling.direction, (math.sin(a), math.cos(a)), atol=exact)
        np.testing.assert_allclose(unit((right - left)[:2]), (math.cos(a), -math.sin(a)), atol=exact)
        pp = decode_action(Selection("pick_place", k, row, col, 0.0), stack, obs, cfg)
        assert isinstance(pp, PickPlace)
        np.testing.assert_allclose(pp.pick, table_point(img((row, col)), obs.depth), atol=1e-9)
        np.testing.assert_allclose(pp.place, table_point(img((row, col + place_dc)), obs.depth), atol=1e-9)
        drag = np.array(pp.place[:2]) - np.array(pp.pick[:2])
        if pp.pick[2] == pp.place[2]:
            assert np.linalg.norm(drag) == pytest.approx(place_dc / zoom * (HEIGHT - pp.pick[2]) / F_PX, rel=1e-9)


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("target", [None, Pose2D(0.04, -0.03, 0.6)])
def test_aligned_flings_land_at_the_target_whatever_the_view(policy: ValueMapPolicy, target: Pose2D | None) -> None:
    """fling_place: target (the paper's Aligned-Fling): the grasps are the pixel's, the
    swing is towards the goal garment's top and the release lies offset behind the target,
    in every view; pick&places decode as before."""
    obs = observation()
    grasped = policy.config
    aligned = grasped.model_copy(update={"fling_place": "target", "fling_place_offset": 0.12})
    stack = policy.build_views(obs, target, obs.truth["mask"])
    pose = target or Pose2D()
    top = np.array([-math.sin(pose.theta), math.cos(pose.theta)])
    for k in range(len(stack)):
        sel = Selection("fling", k, 30, 29, 0.0)
        a, g = decode_action(sel, stack, obs, aligned, target), decode_action(sel, stack, obs, grasped, target)
        assert (a.left, a.right, a.height) == (g.left, g.right, g.height)
        assert g.place is None
        np.testing.assert_allclose(a.direction, top, atol=1e-12)
        np.testing.assert_allclose(a.place, np.array([pose.x, pose.y]) - 0.12 * top, atol=1e-12)
        pp = Selection("pick_place", k, 30, 29, 0.0)
        assert decode_action(pp, stack, obs, aligned, target) == decode_action(pp, stack, obs, grasped, target)


def test_depth_holes_fall_back_to_the_table_plane(policy: ValueMapPolicy) -> None:
    obs = observation()
    obs.depth[:] = 0.0  # a sensor that returned nothing
    stack = policy.build_views(obs, None, obs.truth["mask"])
    pts = lift_view_pixels(stack, np.array([0, 1]), np.array([[30.0, 30.0], [10.0, 50.0]]), obs)
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-12)


def test_goal_conditioning_puts_the_target_at_the_view_centre(policy: ValueMapPolicy) -> None:
    obs = observation()
    target = Pose2D(0.05, 0.02, math.radians(30))
    stack = policy.build_views(obs, target, obs.truth["mask"])
    c = (policy.config.resolution - 1) / 2
    # The target point is the view centre, and its heading (the garment's top) is view up.
    top = np.array([target.x - 0.05 * math.sin(target.theta), target.y + 0.05 * math.cos(target.theta), 0.0])
    uv = obs.camera.table_to_pixel(np.array([[target.x, target.y, 0.0], top]))
    k0 = list(stack.rotations).index(0.0)  # rotation 0, first scale
    v = stack.image_to_view(k0, uv[:, ::-1])
    np.testing.assert_allclose(v[0], (c, c), atol=1e-9)
    assert v[1, 1] == pytest.approx(c, abs=1e-9) and v[1, 0] < c


# ------------------------------------------------------------------------ valid pixels
def test_argmax_skips_off_cloth_border_unreachable_and_crossing_pixels(policy: ValueMapPolicy) -> None:
    obs = observation()
    cfg = policy.config
    stack = policy.build_views(obs, None, obs.truth["mask"])
    cloth = stack.lookup(obs.truth["mask"])
    angles = stack.rotations + stack.base_angle
    valid = static_valid_masks(cloth, angles, cfg)
    rng = np.random.default_rng(0)
    values = rng.random((2,) + cloth.shape)
    b, w = cfg.px(16), cfg.px(16)
    k_ok = int(np.flatnonzero((angles == 0.0) & (stack.scales == 2.0))[0])  # sleeves reach the border

    def plant(p: int, k: int, r: int, c: int, v: float) -> None:
        assert v == 60.0 or not valid[p, k, r, c]  # each planted peak but the last is invalid
        values[p, k, r, c] = v

    off = np.argwhere(~cloth[k_ok, b:-b, b:-b])[0] + b
    plant(1, k_ok, *off, 100.0)  # off the cloth
    edge = np.argwhere(cloth[k_ok, b:-b, :b])[0] + (b, 0)
    plant(1, k_ok, *edge, 90.0)  # on the cloth but within the border
    one_off = np.argwhere(cloth[k_ok] & ~np.roll(cloth[k_ok], -w, axis=1))
    one_off = one_off[(one_off >= b).all(1) & (one_off < cfg.resolution - b).all(1)][0]
    plant(0, k_ok, *one_off, 80.0)  # fling centre on cloth, right grasp off it
    k_cross = int(np.flatnonzero(np.abs(angles) > 90)[0])
    inside = np.argwhere(valid[1, k_cross])[0]
    plant(0, k_cross, *inside, 70.0)  # a fling whose arms would cross

    def points(p: np.ndarray, k: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        vrc = action_view_pixels(p, r, c, cfg)
        return lift_view_pixels(stack, np.repeat(k, 2), vrc.reshape(-1, 2), obs).reshape(-1, 2, 3)

    right_half = np.argwhere(valid[1, k_ok])
    far = right_half[np.argmax(right_half[:, 1])]
    plant(1, k_ok, *far, 60.0)  # on cloth, but at x > 0: unreachable below
    calls: list[int] = []

    def reachable(pts: np.ndarray) -> np.ndarray:
        calls.append(len(pts))
        return pts[:, 0] < 0.0

    sel = select_action(np.where(valid, values, -np.inf), valid, points=points, reachable=reachable)
    assert sel is not None and sel.value < 60.0
    p = PRIMITIVES.index(sel.primitive)
    assert valid[p, sel.view, sel.row, sel.col]
    assert (points(np.array([p]), np.array([sel.view]), np.array([sel.row]), np.array([sel.col]))[0, :, 0] < 0).all()
    assert sum(calls) < 5000  # only the best candidates were lifted and checked
    # Without the reachability check the planted unreachable pixel wins.
    sel2 = select_action(np.where(valid, values, -np.inf), valid)
    assert (sel2.primitive, sel2.view, sel2.row, sel2.col) == ("pick_place", k_ok, *far)


def test_act_respects_the_mask_reachability_and_refusals() -> None:
    obs = observation()
    mask = obs.truth["mask"]
    seen: list[np.ndarray] = []

    def reachable(pts: np.ndarray) -> np.ndarray:
        seen.append(pts)
        return pts[:, 0] < -0.02

    pol = ValueMapPolicy(ValueMapConfig.compact(**FAST), reachable=reachable)
    first = pol.act(obs, Pose2D())
    pts = np.array([first.left, first.right] if isinstance(first, Fling) else [first.pick])
    assert (pts[:, 0] < -0.02).all() and seen
    uv = np.round(obs.camera.table_to_pixel(pts)).astype(int)
    assert mask[uv[:, 1], uv[:, 0]].all()  # the grasps lie on the cloth
    sel = pol.last_selection
    b = pol.config.px(16)
    assert b <= sel.row < 64 - b and b <= sel.col < 64 - b
    assert pol.last_maps[sel.primitive]["valid"][sel.row, sel.col]
    assert pol.last_maps["fling"]["combined"].shape == (64, 64)
    assert pol.last_info["views_scored"] <= pol.last_info["views"]
    second = pol.act(obs, Pose2D(), refused=[first])
    assert second != first and pol.last_selection.key != sel.key
    if type(second) is type(first):  # not the refused one's neighbour either
        assert np.linalg.norm(grasps(second)[:, :2] - grasps(first)[:, :2], axis=1).max() >= pol.refused_radius
    third = pol.act(obs, Pose2D(), refused=[first, second])  # a refusal streak
    assert third not in (first, second)
    only_pp = pol.act(obs, Pose2D(), primitives=("pick_place",))
    assert isinstance(only_pp, PickPlace)
    with pytest.raises(ValueError, match="no valid pixel"):
        pol.act(observation(np.zeros((N, N), bool)), Pose2D())


def grasps(action: Fling | PickPlace) -> np.ndarray:
    """The points a refusal is judged by: a fling's two grasps, a pick&place's pick."""
    return np.array([action.left, action.right] if isinstance(action, Fling) else [action.pick])


def test_act_passes_over_what_the_dry_run_refuses() -> None:
    obs = observation()
    best = ValueMapPolicy(ValueMapConfig.compact(**FAST)).act(obs, Pose2D())
    x = grasps(best)[:, 0]
    side = 1.0 if x.mean() < 0 else -1.0  # feasible: only the other side of the shirt

    checked: list[object] = []

    def feasible(action: Fling | PickPlace) -> str | None:
        checked.append(action)
        return None if (side * grasps(action)[:, 0] > side * x.mean() + 0.02).all() else "out of reach"

    pol = ValueMapPolicy(ValueMapConfig.compact(**FAST), max_checks=50)
    chosen = pol.act(obs, Pose2D(), feasible=feasible)
    assert feasible(chosen) is None and checked[0] == best
    assert pol.last_info["passed_over"] == len(checked) - 2 >= 1  # the last check: this test's own
    passed = checked[:-2]
    for a, b in zip(passed, passed[1:]):  # each next one outside the last one's radius
        if type(a) is type(b):
            assert np.linalg.norm(grasps(a)[:, :2] - grasps(b)[:, :2], axis=1).max() >= pol.refused_radius

    never: list[object] = []
    capped = ValueMapPolicy(ValueMapConfig.compact(**FAST), max_checks=3)
    offered = capped.act(obs, Pose2D(), feasible=lambda a: never.append(a) or "no")
    # The 3 checks, then one for the other primitive's best; then the best remaining one, unchecked.
    assert never[0] == best and len(never) == 4 and capped.last_info["passed_over"] == 3
    assert type(never[3]) is not type(never[2]) and capped.last_info["fallback"] is None
    assert offered not in never

    # Checks spent on one primitive's region (flings the arms cannot do): the other
    # primitive's best is offered if its dry run passes, not a fourth fling unchecked.
    kind = type(best)
    spent: list[object] = []
    switched = ValueMapPolicy(ValueMapConfig.compact(**FAST), max_checks=3)
    offered = switched.act(obs, Pose2D(),
                           feasible=lambda a: spent.append(a) or ("infeasible" if isinstance(a, kind) else None))
    assert all(isinstance(a, kind) for a in spent[:3])  # the best 3 (seeded): all of that kind
    assert len(spent) == 4 and offered == spent[3] and not isinstance(offered, kind)
    assert switched.last_info["fallback"] == ("pick_place" if kind is Fling else "fling")
    assert ValueMapPolicy(ValueMapConfig.compact(**FAST), max_checks=0).act(
        obs, Pose2D(), feasible=lambda a: pytest.fail("max_checks 0 runs no dry run")) == best


def test_coarse_to_fine_finds_an_optimum_between_coarse_views(policy: ValueMapPolicy) -> None:
    cfg = ValueMapConfig.compact()
    coarse = coarse_views(cfg)
    assert len(coarse) == 8 * 3
    near = neighbour_views(cfg, 0)  # rotation -180, scale 0.75: wraps to 157.5
    rot = np.asarray(cfg.rotations)[near // len(cfg.scales)]
    assert sorted(set(rot)) == [-180.0, -157.5, 157.5] and len(near) == 6
    pol = ValueMapPolicy(cfg)
    obs = observation()
    rot_all = np.repeat(cfg.rotations, len(cfg.scales))
    sc_all = np.tile(cfg.scales, len(cfg.rotations))
    stack = pol.build_views(obs, None, obs.truth["mask"])
    view_of = {stack.views[k].tobytes(): k for k in range(len(stack))}

    def landscape(views: np.ndarray) -> np.ndarray:
        """Smooth over views, best at rotation 67.5, scale 2 (neither is a coarse value)."""
        ks = np.array([view_of[v.tobytes()] for v in views])
        score = -((rot_all[ks] - 67.5) / 45.0) ** 2 - (sc_all[ks] - 2.0) ** 2
        out = np.zeros((len(ks), 2, 2, 64, 64), np.float32)
        out[:, :, 1] = score[:, None, None, None]
        return out

    pol.evaluate = landscape  # type: ignore[method-assign]
    pol.act(obs, None, primitives=("pick_place",))
    assert (pol.last_info["rotation"], pol.last_info["scale"]) == (67.5, 2.0)
    assert pol.last_info["views_scored"] < 40


# --------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip(tmp_path, monkeypatch) -> None:
    cfg = ValueMapConfig.compact(category="shirt")
    torch.manual_seed(3)
    net = FactorisedValueNet(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x = torch.rand(2, cfg.in_channels, 64, 64)
    net(x).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "shirt.pt", net.eval(), opt, extra={"episodes": 12, "note": "test"})
    loaded = load_checkpoint(path, cfg)
    assert loaded.extra == {"episodes": 12, "note": "test"} and loaded.optimizer_state is not None
    assert loaded.metadata["variant"] == "compact" and loaded.metadata["views"]["resolution"] == 64
    with torch.inference_mode():
        torch.testing.assert_close(loaded.model.eval()(x), net(x))
    assert load_checkpoint(path).config == cfg  # config from the file
    pol = ValueMapPolicy(checkpoint=path)
    assert pol.config == cfg
    assert isinstance(make_policy({"value_maps": {"checkpoint": str(path)}}), ValueMapPolicy)
    # A tree's settings apply over the checkpoint's own (not over the paper preset's).
    reads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: reads.append(a[0]) or real_load(*a, **k))
    aligned = make_policy({"value_maps": {"checkpoint": str(path), "fling_place": "target", "alpha": 0.4}})
    assert aligned.config == cfg.model_copy(update={"fling_place": "target", "alpha": 0.4})
    assert len(reads) == 1  # the file is read once, overrides or not
    with pytest.raises(PolicySpecError, match="views.resolution: expected 128, found 64"):
        make_policy({"value_maps": {"checkpoint": str(path), "resolution": 128}})


def test_mismatched_checkpoint_is_refused_with_the_differences(tmp_path) -> None:
    cfg = ValueMapConfig.compact()
    path = save_checkpoint(tmp_path / "ckpt.pt", FactorisedValueNet(cfg))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path, ValueMapConfig.compact(category="pants", resolution=128))
    msg = str(err.value)
    assert str(path) in msg
    assert "category: expected 'pants', found 'shirt'" in msg
    assert "views.resolution: expected 128, found 64" in msg
    with pytest.raises(CheckpointError, match=r"network\.encoder_channels: expected \[32, 64"):
        load_checkpoint(path, ValueMapConfig.paper(resolution=64))
    with pytest.raises(CheckpointError, match=r"views\.rotations"):
        ValueMapPolicy(ValueMapConfig.compact(**FAST), checkpoint=path)


def test_extra_must_be_plain_data(tmp_path) -> None:
    net = FactorisedValueNet(ValueMapConfig.compact())
    with pytest.raises(TypeError, match=r"extra\.stats\[1\]: ndarray is not plain data"):
        save_checkpoint(tmp_path / "x.pt", net, extra={"stats": [1, np.zeros(3)]})
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_corrupt_and_foreign_files_are_refused(tmp_path) -> None:
    cfg = ValueMapConfig.compact()
    good = save_checkpoint(tmp_path / "good.pt", FactorisedValueNet(cfg))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4096))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:2000])
    bare = tmp_path / "bare.pt"
    torch.save(FactorisedValueNet(cfg).state_dict(), bare)
    for path, pattern in [(corrupt, "not a readable checkpoint"), (truncated, "not a readable checkpoint"),
                          (bare, "not a funnels value-map checkpoint"), (tmp_path / "missing.pt", "no such file")]:
        with pytest.raises(CheckpointError, match=pattern) as err:
            load_checkpoint(path, cfg)
        assert str(path) in str(err.value)


def test_device_spelling_is_checked_as_torch_checks_it() -> None:
    """A tree's ``device`` is checked without importing torch; the spelled-out device
    types must accept what torch accepts and refuse what it refuses."""
    import warnings

    from funnels.skills.policies.value_map_config import DEVICE_TYPES, check_device

    def torch_accepts(name: str) -> bool:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch warns of its deprecated types
                torch.device(name)
            return True
        except RuntimeError:
            return False

    names = [*DEVICE_TYPES, *(f"{t}:3" for t in DEVICE_TYPES),
             "cdua", "gpu", "CUDA", "cuda:", "cuda:-1", "cuda:01", "cuda:0:1", ":0", " cuda", "tpu9"]
    for name in names:
        try:
            check_device(name)
            ours = True
        except ValueError:
            ours = False
        assert ours == torch_accepts(name), name


def test_validating_a_tree_with_a_learned_policy_does_not_import_torch(tmp_path: Path) -> None:
    """``funnels validate`` is the loop a tree's author runs; torch costs it 3-4 s."""
    import subprocess
    import sys

    tree = tmp_path / "t.yaml"
    tree.write_text("name: t\nroot:\n  canonicalize_align:\n    target: {x: 0.0, y: 0.0, theta: 0.0}\n"
                    "    policy: {value_maps: {checkpoint: funnel_shirt.pt, alpha: 2}}\n    metrics: \"{f}\"\n")
    code = ("import sys\nfrom funnels.behaviours.cli import main\n"
            f"rc = main(['validate', {str(tree)!r}])\nprint('torch' in sys.modules, rc)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.stdout.split()[-2:] == ["False", "2"], proc.stdout + proc.stderr
    assert "t.yaml:5:13: 'canonicalize_align.policy'" in proc.stderr and "alpha" in proc.stderr, proc.stderr


def test_policy_options_from_a_tree() -> None:
    pol = make_policy({"value_maps": {"variant": "compact", "alpha": 0.35}})
    assert isinstance(pol, ValueMapPolicy) and pol.config.variant == "compact" and pol.config.alpha == 0.35
    with pytest.raises(PolicySpecError, match="unknown variant 'huge'"):
        make_policy({"value_maps": {"variant": "huge"}})
    with pytest.raises(PolicySpecError, match="resolution"):
        make_policy({"value_maps": {"variant": "compact", "resolution": 60}})
    assert make_policy({"value_maps": {"variant": "compact", "device": "auto"}}).device.type == (
        "cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(PolicySpecError, match="device: expected auto, cpu, cuda or cuda:N, found 'tpu9'"):
        make_policy({"value_maps": {"device": "tpu9"}})
    if not torch.cuda.is_available():  # a tree naming the robot PC's GPU, run on a laptop
        check_policy({"value_maps": {"device": "cuda"}})  # spelt right: the tree loads
        with pytest.raises(PolicySpecError, match="device 'cuda': torch sees no GPU here"):
            make_policy({"value_maps": {"device": "cuda"}})
    pol = make_policy({"value_maps": {"refused_radius": 0.08, "max_checks": 2}})
    assert (pol.refused_radius, pol.max_checks, pol.config.variant) == (0.08, 2, "compact")
    with pytest.raises(PolicySpecError, match="max_checks must be a whole number >= 0, found 2.5"):
        make_policy({"value_maps": {"max_checks": 2.5}})
    with pytest.raises(PolicySpecError, match="refused_radius must be a number >= 0, found 'far'"):
        make_policy({"value_maps": {"refused_radius": "far"}})
