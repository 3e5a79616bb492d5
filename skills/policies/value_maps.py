"""The Cloth Funnels policy: factorised spatial action value maps over a view stack.

A top-down image becomes K rotated and zoomed views (:mod:`funnels.perception.views`);
a network with two encoders (one per reward term: canonicalization C, alignment A), each
with a decoder per primitive (fling, pick&place), scores every pixel of every view; the
maps combine as ``(1 - alpha) V_C + alpha V_A`` and the best valid pixel over primitives,
views and positions is the action.

**Goal conditioning.** The target pose ``(x, y, theta)`` is made canonical *before* the
views are built: every view is centred on the target's table position and turned by the
target's heading, so in the view at rotation 0 the goal garment would lie centred with
its top (neck, waist band) towards the view's top. The alignment maps thus score "how
far from the canonical pose", the one goal they are trained on, and the canonicalization
maps (pose-invariant) are unaffected. The positional grid is in this goal frame.

**Decoding** (pixels at 128 px, scaled to the resolution and rounded to whole pixels):

* Fling at view pixel (row, col): grasps at (row, col - 16) ("left") and (row, col + 16)
  ("right"), so a view's rotation sets the grasp line and its zoom the width. The fling
  ``direction`` is the table-frame unit vector perpendicular to the grasp line, on the
  side of the view's *up* (towards row 0): the cloth is swung towards, and laid down
  along, the view's top. With the sim's top-down camera (image up = table +y) a view at
  total angle ``a`` (its rotation plus the target's heading, degrees) grasps along
  ``(cos a, -sin a)`` and flings along ``(sin a, cos a)``. The grasp line's midpoint is
  released where it was grasped (``fling_place: grasped``, FlingBot's).
* With ``fling_place: target`` the fling is the paper's Aligned-Fling ("the fling's
  location and direction follow the target alignment"): whatever the view, it swings
  towards the target garment's top and the grasp line is released
  ``fling_place_offset`` m behind the target position, so the view's rotation and zoom
  only choose which two points are grasped. Released where grasped, the garment lands
  wherever those points lay: the expert's actions mapped to such flings reached a
  best-step IoU 0.17 below the expert's own, and none below it laid at the target
  (``bench/mapped_expert.py``, session 36).
  REFERENCE.md words the grasp as (row +- 16, col); the brief for this module puts the
  grasp line along the row so that "up" is the fling direction, and that is what is done.
* Pick&place at (row, col): pick there, place at (row, col + 10), "10 px further along
  the row", so the zoom sets the drag distance and the rotation its direction.
* Points go back through the view's inverse affine matrix to the image and are lifted to
  3D with the depth image (:meth:`CameraModel.pixel_to_table`); a place point outside the
  image is put on the table plane.

**Valid pixels**: the grasp (both fling grasps) on the cloth mask, at least 16 px from
the view border, every point reachable by the ``reachable(points) -> bool`` callable
(default: all), and for flings the total view angle within +-``fling_rotation_limit``
(the public implementation's +-90 deg, so the "left" grasp stays on the left arm's side
and the arms never cross).

**Speed** (``bench/policy_speed.py``, 2 threads on this project's shared 2-core machine):
the paper-size network (:meth:`ValueMapConfig.paper`, 12.6 M parameters, 16 GFLOP a
view) is a GPU network: ~35 s wall, ~19 CPU-s for the 96-view stack.
:meth:`ValueMapConfig.compact` (0.8 M parameters, 64 px views, ~37 of the 96 views
scored by a coarse-to-fine search, 163x fewer FLOPs) acts in ~0.2 CPU-s (0.4 s wall
with other jobs on the cores).
"""

from __future__ import annotations

import copy
import importlib.metadata
import math
import os
import tempfile
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import ValidationError
from torch import nn

from funnels.perception.views import (
    CHANNELS,
    ViewStack,
    adaptive_scale_factor,
    build_view_stack,
    rc_to_uv,
)
from funnels.robots.base import Action, Fling, Observation, PickPlace, Pose2D
from funnels.skills.policies.value_map_config import (  # the torch-free part
    ValueMapConfig,
    check_device,
    one_line,
    parse_options,
)

PRIMITIVES: tuple[str, str] = ("fling", "pick_place")
TERMS: tuple[str, str] = ("canonicalization", "alignment")
CHECKPOINT_FORMAT = "funnels.value_maps"
CHECKPOINT_VERSION = 1
#: Points (N, 3) in the table frame -> (N,) bool, True where both arms can work there.
Reachability = Callable[[np.ndarray], np.ndarray]


# ---------------------------------------------------------------------------- network
class DoubleConv(nn.Sequential):
    """(3x3 conv, BatchNorm, ReLU) x 2, as in the public implementation's U-Net."""

    def __init__(self, c_in: int, c_out: int, c_mid: int | None = None) -> None:
        c_mid = c_mid or c_out
        super().__init__(
            nn.Conv2d(c_in, c_mid, 3, padding=1, bias=False), nn.BatchNorm2d(c_mid), nn.ReLU(inplace=True),
            nn.Conv2d(c_mid, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
        )


class UNetEncoder(nn.Module):
    """Features at every level, full resolution first."""

    def __init__(self, c_in: int, channels: Sequence[int]) -> None:
        super().__init__()
        widths = [c_in, *channels]
        self.levels = nn.ModuleList(DoubleConv(widths[i], widths[i + 1]) for i in range(len(channels)))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for i, level in enumerate(self.levels):
            x = level(F.max_pool2d(x, 2) if i else x)
            feats.append(x)
        return feats


class UNetDecoder(nn.Module):
    """Bilinear upsampling, skip concatenation, DoubleConv (mid = in / 2), 1x1 head."""

    def __init__(self, encoder_channels: Sequence[int], channels: Sequence[int]) -> None:
        super().__init__()
        ups, prev = [], encoder_channels[-1]
        for i, c in enumerate(channels):
            c_in = prev + encoder_channels[-2 - i]
            ups.append(DoubleConv(c_in, c, c_in // 2))
            prev = c
        self.ups = nn.ModuleList(ups)
        self.head = nn.Conv2d(prev, 1, 1)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = feats[-1]
        for i, up in enumerate(self.ups):
            skip = feats[-2 - i]
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = up(torch.cat([skip, x], dim=1))
        return self.head(x)


class FactorisedValueNet(nn.Module):
    """Two encoders (C, A), two decoders each (fling, pick&place): four value maps a view.

    ``forward(x)`` takes (B, C, R, R) views as built by ``build_view_stack`` (inputs are
    normalised inside: RGB and mask to [-1, 1], height above the table / 5 cm) and
    returns (B, 2, 2, R, R) indexed [term (C, A), primitive (fling, pick&place)].
    """

    def __init__(self, config: ValueMapConfig) -> None:
        super().__init__()
        self.config = config
        mean, std = [], []
        for name in config.channels:
            n = CHANNELS[name]
            m, s = {"rgb": (0.5, 0.5), "mask": (0.5, 0.5), "depth": (0.0, 0.05)}[name]
            mean += [m] * n
            std += [s] * n
        mean += [0.0, 0.0]
        std += [1.0, 1.0]
        self.register_buffer("mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)
        enc, dec = config.encoder_channels, config.decoder_channels
        self.encoders = nn.ModuleDict({t: UNetEncoder(config.in_channels, enc) for t in TERMS})
        self.decoders = nn.ModuleDict(
            {f"{t}_{p}": UNetDecoder(enc, dec) for t in TERMS for p in PRIMITIVES})

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - self.mean) / self.std
        out = []
        for t in TERMS:
            feats = self.encoders[t](x)
            out.append(torch.cat([self.decoders[f"{t}_{p}"](feats) for p in PRIMITIVES], dim=1))
        return torch.stack(out, dim=1)


def combine(maps: torch.Tensor | np.ndarray, alpha: float) -> torch.Tensor | np.ndarray:
    """(..., 2 terms, 2 primitives, R, R) -> (..., 2 primitives, R, R): (1-a) V_C + a V_A."""
    return (1.0 - alpha) * maps[..., 0, :, :, :] + alpha * maps[..., 1, :, :, :]


def value_loss(maps: torch.Tensor, primitive: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
               targets: torch.Tensor, kind: Literal["smooth_l1", "mse"] = "smooth_l1") -> torch.Tensor:
    """Loss on the chosen pixel only, both terms of the chosen primitive.

    Args:
        maps: (B, 2, 2, R, R) network output.
        primitive: (B,) index into :data:`PRIMITIVES`.
        rows, cols: (B,) chosen pixel.
        targets: (B, 2) per-term targets (delta R_C, delta R_A; the implementation divides
            the deltas by 0.072).
        kind: "smooth_l1" (public implementation) or "mse" (paper).
    """
    b = torch.arange(maps.shape[0], device=maps.device)
    pred = maps[b, :, primitive, rows, cols]  # (B, 2)
    fn = F.smooth_l1_loss if kind == "smooth_l1" else F.mse_loss
    return fn(pred, targets.to(pred.dtype))


def margin_loss(maps: torch.Tensor, primitive: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
                alpha: float, margin: float = 0.8, radius: int = 2) -> torch.Tensor:
    """DQfD's large-margin loss on demonstrations (Hester et al. 2018, "Deep Q-learning
    from Demonstrations", J_E): ``max_a [V(a) + l(a)] - V(a_E)`` over the combined map of
    the demonstration's view, with ``l = margin`` for every pixel of both primitives but
    the expert's and those within ``radius`` pixels of it (same primitive, which decode
    to nearly the same action). The chosen-pixel loss alone says nothing about the other
    pixels of a view, so a policy warm-started on a few demonstrations takes its argmax
    wherever its untrained values happen to peak; this makes the expert's pixel the
    view's best by at least the margin.

    Args:
        maps: (B, 2, 2, R, R) network output.
        primitive, rows, cols: (B,) the expert's pixel.
        alpha: The policy's combination weight (:func:`combine`).
        margin: In the units of the targets (scaled delta rewards; DQfD: 0.8).
        radius: Pixels around the expert's that get no margin.
    """
    comb = combine(maps, alpha)  # (B, 2, R, R)
    n, r = comb.shape[0], comb.shape[-1]
    b = torch.arange(n, device=comb.device)
    grid = torch.arange(r, device=comb.device)
    near = ((grid.view(1, r, 1) - rows.view(n, 1, 1)) ** 2
            + (grid.view(1, 1, r) - cols.view(n, 1, 1)) ** 2) <= radius ** 2  # (B, R, R)
    gap = torch.full_like(comb, margin)
    gap[b, primitive] = torch.where(near, 0.0, margin).to(comb.dtype)
    return ((comb + gap).amax(dim=(1, 2, 3)) - comb[b, primitive, rows, cols]).mean()


def fuse_for_inference(model: FactorisedValueNet) -> FactorisedValueNet:
    """An eval-mode copy with every BatchNorm folded into the conv before it.

    Same outputs as ``model.eval()`` (to float rounding), one pass less over each
    activation, which is what a narrow network on a CPU is bound by.
    """
    fused = copy.deepcopy(model).eval()
    fuse = torch.nn.utils.fusion.fuse_conv_bn_eval
    for mod in list(fused.modules()):
        if isinstance(mod, nn.ModuleList):
            for i, child in enumerate(mod):
                if isinstance(child, DoubleConv):
                    c1, b1, r1, c2, b2, r2 = child
                    mod[i] = nn.Sequential(fuse(c1, b1), r1, fuse(c2, b2), r2)
    return fused


# ------------------------------------------------------------------------ checkpoints
class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable, not a value-map checkpoint, or does not fit."""


def _funnels_version() -> str:
    try:
        return importlib.metadata.version("funnels")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def checkpoint_metadata(config: ValueMapConfig) -> dict[str, Any]:
    """The plain-dict metadata a checkpoint carries (and is checked against on load)."""
    return {
        "category": config.category,
        "variant": config.variant,
        "network": {"encoder_channels": list(config.encoder_channels),
                    "decoder_channels": list(config.decoder_channels),
                    "in_channels": config.in_channels},
        "views": {"rotations": [float(r) for r in config.rotations],
                  "scales": [float(s) for s in config.scales],
                  "resolution": config.resolution,
                  "channels": list(config.channels),
                  "adaptive_scale": config.adaptive_scale,
                  "adaptive_margin": config.adaptive_margin},
        "config": config.model_dump(mode="json"),
        "funnels_version": _funnels_version(),
    }


def _check_plain(value: Any, where: str) -> None:
    """Refuse what ``torch.load(weights_only=True)`` would later refuse, naming where."""
    if isinstance(value, Mapping):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"checkpoint {where}: key {k!r} is not a str or int")
            _check_plain(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
    elif not (value is None or isinstance(value, (str, int, float, bool, torch.Tensor))):
        raise TypeError(f"checkpoint {where}: {type(value).__name__} is not plain data "
                        "(use lists, dicts, numbers, strings or tensors)")


def save_checkpoint(path: str | os.PathLike[str], model: FactorisedValueNet,
                    optimizer: torch.optim.Optimizer | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write weights, optional optimizer state and ``extra`` (plain data) with metadata.

    Written to a temporary file and renamed, so a crash never leaves half a checkpoint.
    ``extra`` must hold only what ``torch.load(weights_only=True)`` accepts (dicts,
    lists, numbers, strings, tensors); anything else raises ``TypeError`` here, not at
    load time.
    """
    path = Path(path)
    _check_plain(dict(extra or {}), "extra")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "metadata": checkpoint_metadata(model.config),
        "state_dict": model.state_dict(),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "extra": dict(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


@dataclass
class LoadedCheckpoint:
    """What :func:`load_checkpoint` returns."""

    model: FactorisedValueNet
    config: ValueMapConfig
    metadata: dict[str, Any]
    optimizer_state: dict[str, Any] | None
    extra: dict[str, Any]


def _differences(expected: Mapping[str, Any], found: Mapping[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key, want in expected.items():
        name = f"{prefix}{key}"
        have = found.get(key, "<missing>") if isinstance(found, Mapping) else "<missing>"
        if isinstance(want, Mapping):
            out += _differences(want, have if isinstance(have, Mapping) else {}, f"{name}.")
        elif not _same(want, have):
            out.append(f"{name}: expected {want!r}, found {have!r}")
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9)
        except (TypeError, ValueError):
            return False
    return a == b


def load_checkpoint(path: str | os.PathLike[str], config: ValueMapConfig | None = None,
                    *, map_location: str | torch.device = "cpu",
                    overrides: Mapping[str, Any] | None = None) -> LoadedCheckpoint:
    """Load a checkpoint, refusing one that does not fit ``config``.

    Args:
        path: The file written by :func:`save_checkpoint`.
        config: What the caller expects; category, network and views must match. None:
            take the configuration stored in the checkpoint.
        map_location: Device for the tensors.
        overrides: With ``config`` None, :class:`ValueMapConfig` fields to change in the
            stored configuration (acting settings such as ``alpha``; the network and views
            must still match).

    Raises:
        CheckpointError: Naming the file and, for a mismatch, every differing field as
            ``field: expected X, found Y``.
        pydantic.ValidationError: ``overrides`` that are not a valid configuration.
    """
    if config is not None and overrides:
        raise ValueError("load_checkpoint: give config or overrides, not both")
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise CheckpointError(f"{path} is not a readable checkpoint "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(payload, Mapping) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format", "<missing>") if isinstance(payload, Mapping) else type(payload).__name__
        raise CheckpointError(f"{path} is not a funnels value-map checkpoint "
                              f"(format: expected {CHECKPOINT_FORMAT!r}, found {found!r})")
    version = payload.get("format_version")
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: format_version: expected <= {CHECKPOINT_VERSION}, found {version!r}")
    meta = payload.get("metadata")
    if not isinstance(meta, Mapping) or "state_dict" not in payload:
        raise CheckpointError(f"{path}: metadata or state_dict missing")
    check = config is not None or bool(overrides)  # the stored config fits itself
    if config is None:
        try:
            config = ValueMapConfig(**meta["config"])
        except (KeyError, TypeError, ValidationError) as exc:
            raise CheckpointError(f"{path}: stored config is invalid ({exc})") from None
        if overrides:
            config = ValueMapConfig(**{**config.model_dump(), **overrides})
    if check:
        expected = checkpoint_metadata(config)
        keys = ("category", "network", "views")
        diffs = _differences({k: expected[k] for k in keys}, meta)
        if diffs:
            raise CheckpointError(f"checkpoint {path} does not match the policy config: " + "; ".join(diffs))
    model = FactorisedValueNet(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the network ({str(exc).splitlines()[0][:300]})") from None
    return LoadedCheckpoint(model=model.to(map_location), config=config, metadata=dict(meta),
                            optimizer_state=payload.get("optimizer"), extra=dict(payload.get("extra") or {}))


# ------------------------------------------------------------------ selection, decoding
@dataclass(frozen=True)
class Selection:
    """The chosen pixel: primitive, view index, (row, col) and its combined value."""

    primitive: str
    view: int
    row: int
    col: int
    value: float

    @property
    def key(self) -> tuple[int, int, int, int]:
        return PRIMITIVES.index(self.primitive), self.view, self.row, self.col


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0


def static_valid_masks(cloth: np.ndarray, angles: np.ndarray, config: ValueMapConfig,
                       primitives: Sequence[str] = PRIMITIVES) -> np.ndarray:
    """Valid pixels before reachability: (2, K, R, R) bool, [fling, pick&place].

    Args:
        cloth: (K, R, R) bool, the cloth mask in each view (``ViewStack.lookup``).
        angles: (K,) total view angles, degrees (rotation plus the target's heading).
        config: Offsets, border and rotation limit.
        primitives: Allowed primitives; the others are all False.
    """
    k, r, _ = cloth.shape
    w, b = config.px(config.fling_half_width_px), config.px(config.border_px)
    inner = np.zeros((r, r), bool)
    inner[b:r - b, b:r - b] = True
    fling = np.zeros_like(cloth)
    if w < r:
        fling[:, :, w:r - w] = cloth[:, :, : r - 2 * w] & cloth[:, :, 2 * w:]
    if config.fling_rotation_limit is not None:
        fling &= (np.abs(_wrap_deg(angles)) <= config.fling_rotation_limit + 1e-9)[:, None, None]
    out = np.stack([fling & inner, cloth & inner])
    for i, p in enumerate(PRIMITIVES):
        if p not in primitives:
            out[i] = False
    return out


def action_view_pixels(primitive: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                       config: ValueMapConfig) -> np.ndarray:
    """The two view pixels (N, 2, 2) an action uses: fling (left, right), p&p (pick, place)."""
    primitive, rows, cols = (np.atleast_1d(np.asarray(a)) for a in (primitive, rows, cols))
    w = config.px(config.fling_half_width_px)
    dr, dc = (config.px(v) for v in config.place_offset_px)
    rc = np.stack([rows, cols], axis=1).astype(np.float64)
    is_fling = (primitive == 0)[:, None]
    first = np.where(is_fling, rc + (0, -w), rc)
    second = np.where(is_fling, rc + (0, w), rc + (dr, dc))
    return np.stack([first, second], axis=1)


def lift_view_pixels(stack: ViewStack, views: np.ndarray, view_rc: np.ndarray,
                     observation: Observation) -> np.ndarray:
    """Table points (N, 3) of view pixels: through the inverse view map, then the depth.

    Pixels that land outside the image, or on a missing depth reading (0, NaN: real
    sensors have holes), are put on the table plane (z = 0).
    """
    img_rc = stack.view_to_image(views, view_rc)
    uv = rc_to_uv(img_rc)
    cam, depth = observation.camera, observation.depth
    h, w = depth.shape[:2]
    rows, cols = np.round(img_rc[:, 0]).astype(np.intp), np.round(img_rc[:, 1]).astype(np.intp)
    good = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    d = np.zeros(len(uv))
    d[good] = depth[rows[good], cols[good]]
    good &= np.isfinite(d) & (d > 0)
    pts = cam.pixel_to_table(uv)
    if good.any():
        pts[good] = cam.pixel_to_table(uv[good], depth)
    return pts


def select_action(combined: np.ndarray, valid: np.ndarray, *,
                  points: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
                  reachable: Reachability | None = None,
                  exclude: set[tuple[int, int, int, int]] | frozenset = frozenset(),
                  reject: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                  first_chunk: int = 256) -> Selection | None:
    """Argmax of ``combined`` over the pixels ``valid`` marks and ``reachable`` accepts.

    Candidates are taken best first in growing chunks (argpartition, not a full sort),
    and only they are lifted and checked, so an expensive ``reachable`` (IK) is called on
    a few hundred points, not on millions.

    Args:
        combined: (2, K, R, R) combined values, [fling, pick&place].
        valid: (2, K, R, R) bool, e.g. from :func:`static_valid_masks`.
        points: ``points(primitive, view, row, col) -> (N, 2, 3)`` table points of each
            candidate's two action points (needed with ``reachable``).
        reachable: ``reachable(points (M, 3)) -> (M,) bool``; None: everything reachable.
        exclude: (primitive index, view, row, col) keys never to choose (refused actions).
        reject: ``reject(primitive index (M,), points (M, 2, 3)) -> (M,) bool``, True
            for candidates not to choose (e.g. too near a refused action; needs ``points``).
        first_chunk: Candidates in the first chunk (each next one is 8x larger).

    Returns:
        The best valid selection, or None if no pixel is valid.
    """
    flat = np.flatnonzero(valid.ravel())
    if flat.size == 0:
        return None
    vals = combined.ravel()[flat].astype(np.float64)
    done, n = 0, first_chunk
    while done < flat.size:
        n = min(n, flat.size)
        if n < flat.size:
            top = np.argpartition(-vals, n - 1)[:n]
            top = top[np.lexsort((flat[top], -vals[top]))]  # best first, ties by index
        else:
            top = np.lexsort((flat, -vals))
        cand = top[done:n]
        p, k, r, c = np.unravel_index(flat[cand], combined.shape)
        ok = np.ones(len(cand), bool)
        if exclude:
            ok &= np.array([(int(a), int(b), int(d), int(e)) not in exclude for a, b, d, e in zip(p, k, r, c)])
        if (reachable is not None or reject is not None) and ok.any():
            if points is None:
                raise ValueError("select_action needs points= to check reachability or reject")
            idx = np.flatnonzero(ok)
            pts = points(p[idx], k[idx], r[idx], c[idx])  # (M, 2, 3)
            keep = np.ones(len(idx), bool)
            if reject is not None:
                keep &= ~np.asarray(reject(p[idx], pts), dtype=bool)
            if reachable is not None and keep.any():
                j = np.flatnonzero(keep)
                keep[j] = np.asarray(reachable(pts[j].reshape(-1, 3)), dtype=bool).reshape(len(j), -1).all(axis=1)
            ok[idx] = keep
        if ok.any():
            i = int(np.flatnonzero(ok)[0])
            return Selection(PRIMITIVES[int(p[i])], int(k[i]), int(r[i]), int(c[i]), float(vals[cand[i]]))
        done, n = n, n * 8
    return None


def _as_pose(target: Pose2D | Sequence[float] | None) -> Pose2D:
    """A goal pose given as a Pose2D, (x, y, theta) or None (the table centre, heading 0)."""
    return Pose2D() if target is None else (target if isinstance(target, Pose2D) else Pose2D(*target))


def aligned_fling_landing(target: Pose2D | Sequence[float] | None,
                          offset: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """An Aligned-Fling's (direction, place): swung towards the goal garment's top, the
    grasp line released ``offset`` m behind ``target`` (None: the table centre, heading 0)."""
    pose = _as_pose(target)
    top = np.array([-math.sin(pose.theta), math.cos(pose.theta)])
    place = np.array([pose.x, pose.y]) - top * offset
    return (float(top[0]), float(top[1])), (float(place[0]), float(place[1]))


def decode_action(selection: Selection, stack: ViewStack, observation: Observation,
                  config: ValueMapConfig, target: Pose2D | Sequence[float] | None = None) -> Fling | PickPlace:
    """Turn a chosen pixel into a table-frame :class:`Fling` or :class:`PickPlace`.

    See the module docstring for the pixel offsets and the fling direction convention.
    The fling's ``width`` stays None (the backend's spread); its ``place`` is None
    (released where grasped) unless ``config.fling_place`` is "target", which lays it
    at ``target`` (the goal pose; None: the table centre, heading 0).
    """
    p = PRIMITIVES.index(selection.primitive)
    vrc = action_view_pixels(np.array([p]), np.array([selection.row]), np.array([selection.col]), config)[0]
    a, b = lift_view_pixels(stack, np.array([selection.view] * 2), vrc, observation)
    if selection.primitive == "pick_place":
        return PickPlace(pick=_point(a), place=_point(b), lift=config.pick_place_lift)
    if config.fling_place == "target":
        direction, place = aligned_fling_landing(target, config.fling_place_offset)
        return Fling(left=_point(a), right=_point(b), height=config.fling_height, direction=direction, place=place)
    # Direction: the view's up at the grasp midpoint, on the table plane, made exactly
    # perpendicular to the grasp line (a tilted camera would skew it otherwise).
    mid = stack.view_to_image(selection.view, [[selection.row, selection.col]])
    up = stack.up_direction(selection.view)
    ends = observation.camera.pixel_to_table(rc_to_uv(np.vstack([mid, mid + 8.0 * up])))
    d = ends[1, :2] - ends[0, :2]
    g = b[:2] - a[:2]
    g /= np.linalg.norm(g)
    d -= d.dot(g) * g
    d /= np.linalg.norm(d)
    return Fling(left=_point(a), right=_point(b), height=config.fling_height,
                 direction=(float(d[0]), float(d[1])))


def near_actions(actions: Sequence[Fling | PickPlace], radius: float) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``reject(primitive, points)`` for :func:`select_action`: True for candidates within
    ``radius`` (m, on the table plane) of one of ``actions`` of the same primitive; a
    fling when both its grasps are (left to left, right to right), a pick&place when its
    pick is (as the expert's ``refused_radius``)."""
    flings = np.array([[a.left[:2], a.right[:2]] for a in actions if isinstance(a, Fling)]).reshape(-1, 2, 2)
    picks = np.array([a.pick[:2] for a in actions if isinstance(a, PickPlace)]).reshape(-1, 2)

    def reject(primitive: np.ndarray, points: np.ndarray) -> np.ndarray:
        xy = np.asarray(points)[:, :, :2]
        out = np.zeros(len(xy), bool)
        fl, pp = primitive == PRIMITIVES.index("fling"), primitive == PRIMITIVES.index("pick_place")
        if len(flings) and fl.any():
            d = np.linalg.norm(xy[fl, None] - flings[None], axis=-1).max(axis=-1)  # (M, F)
            out[fl] = (d < radius).any(axis=1)
        if len(picks) and pp.any():
            d = np.linalg.norm(xy[pp, None, 0] - picks[None], axis=-1)
            out[pp] = (d < radius).any(axis=1)
        return out

    return reject


def _point(p: np.ndarray) -> tuple[float, float, float]:
    return float(p[0]), float(p[1]), float(p[2])


# ------------------------------------------------------------------------------ search
def coarse_views(config: ValueMapConfig) -> np.ndarray:
    """View indices of the coarse pass: strided rotations x strided scales."""
    n_rot, n_sc = len(config.rotations), len(config.scales)
    ri = np.arange(0, n_rot, config.coarse_rotation_stride)
    si = np.arange(0, n_sc, config.coarse_scale_stride)
    return (ri[:, None] * n_sc + si[None, :]).ravel()


def neighbour_views(config: ValueMapConfig, view: int) -> np.ndarray:
    """Views within ``refine_radius`` rotation steps (angularly, wrapping) and scale steps."""
    rot = np.asarray(config.rotations, dtype=np.float64)
    n_sc = len(config.scales)
    i_rot, i_sc = divmod(int(view), n_sc)
    step = float(np.median(np.abs(np.diff(rot)))) if len(rot) > 1 else 360.0
    near_rot = np.flatnonzero(np.abs(_wrap_deg(rot - rot[i_rot])) <= config.refine_radius * step + 1e-6)
    near_sc = np.arange(max(0, i_sc - config.refine_radius), min(n_sc, i_sc + config.refine_radius + 1))
    return (near_rot[:, None] * n_sc + near_sc[None, :]).ravel()


# ------------------------------------------------------------------------------ policy
def _target_frame(observation: Observation, target: Pose2D | Sequence[float] | None) -> tuple[np.ndarray, float]:
    """The image (row, col) of the target position and its heading as an image angle.

    The angle (degrees, counter-clockwise as displayed) is that of the goal garment's
    top direction ``(-sin theta, cos theta)`` relative to image up, measured through the
    camera so any camera pose works; the views are turned by minus it.
    """
    pose = _as_pose(target)
    cam = observation.camera
    top = np.array([-math.sin(pose.theta), math.cos(pose.theta)])
    uv = cam.table_to_pixel(np.array([[pose.x, pose.y, 0.0], [pose.x + 0.1 * top[0], pose.y + 0.1 * top[1], 0.0]]))
    v = uv[1] - uv[0]  # (dx, dy) with y down
    angle = math.degrees(math.atan2(-v[0], -v[1]))
    return np.array([uv[0, 1], uv[0, 0]]), angle


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """A torch device from a tree's or config's ``device``: "auto" (the first GPU when
    there is one, else the CPU), "cpu", "cuda", "cuda:N", ...

    Raises:
        ValueError: A misspelt device, or a GPU asked for where torch sees none.
    """
    if not isinstance(name, torch.device):
        try:
            check_device(name)
        except ValueError as exc:
            raise ValueError(f"device: {exc}") from None
        if name == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(name)!r}: torch sees no GPU here (use auto or cpu)")
    return device


class ValueMapPolicy:
    """The learned funnel policy: ``act(observation, target) -> Fling | PickPlace``.

    Without a checkpoint the network is freshly initialised (seeded): useful for tests,
    benchmarks and as the start of training, not for acting.

    Args:
        config: Network, views and search; None takes the checkpoint's, or without one
            :meth:`ValueMapConfig.compact` (this project acts on CPUs; the config's own
            defaults are the paper's).
        checkpoint: A file written by :func:`save_checkpoint`; checked against ``config``.
        reachable: ``reachable(points (N, 3)) -> (N,) bool`` in the table frame; every
            action point must pass (default: all reachable). E.g. a wrapper around
            ``funnels.robots.kinematics.DualArm.reachable``.
        device: Torch device for the network ("auto": the GPU when there is one; see
            :func:`resolve_device`).
        seed: Initialisation seed when there is no checkpoint.
        refused_radius: No action is offered with its grasps (a pick&place: its pick)
            this close (m) to those of one refused on the cloth as it lies now, or passed
            over by the dry run: the next-best pixel is usually the refused one's
            neighbour, and was refused the same way (blow-ups, reach).
        max_checks: Dry runs (``feasible``) spent per action before the best remaining
            one is offered unchecked (the backend's start still checks it); when all of
            them are refused, each other primitive's best gets one dry run first and is
            offered if it passes.
        overrides: With a checkpoint and no ``config``: fields of its stored config to
            change (see :func:`load_checkpoint`).

    Attributes:
        last_maps: Value maps of the chosen view, for logging: ``{"fling"|"pick_place":
            {"canonicalization", "alignment", "combined": (R, R) float32, "valid": (R, R)
            bool}, "view", "rotation", "scale", "angle", "pixel", "primitive", "value",
            "rgb": (R, R, 3) uint8 view image}``; None before the first ``act``.
        last_info: A small summary of the last choice (also timings), for the tree log.
    """

    name = "value_maps"

    def __init__(self, config: ValueMapConfig | None = None, checkpoint: str | os.PathLike[str] | None = None,
                 *, reachable: Reachability | None = None, device: str | torch.device = "cpu",
                 seed: int = 0, refused_radius: float = 0.05, max_checks: int = 8,
                 overrides: Mapping[str, Any] | None = None) -> None:
        self.device = resolve_device(device)
        self.refused_radius, self.max_checks = float(refused_radius), int(max_checks)
        if checkpoint is not None:
            loaded = load_checkpoint(checkpoint, config, map_location=self.device, overrides=overrides)
            self.config, model = loaded.config, loaded.model
        else:
            self.config = config or ValueMapConfig.compact()
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                model = FactorisedValueNet(self.config)
        self.reachable = reachable
        self.set_model(model)
        self.last_maps: dict[str, Any] | None = None
        self.last_info: dict[str, Any] = {}
        self.last_selection: Selection | None = None
        # Recent actions -> their pixel keys, so refused ones are not offered again.
        self._issued: OrderedDict[Action, tuple[int, int, int, int]] = OrderedDict()

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> ValueMapPolicy:
        """Build from a tree's ``{value_maps: {...}}`` options.

        Keys: ``checkpoint`` (a path, or the name of a shipped one such as
        ``funnel_shirt.pt``), ``variant`` ("paper", "compact", "implementation"),
        ``device``, ``refused_radius``, ``max_checks``, and any :class:`ValueMapConfig`
        field as an override: of the checkpoint's own settings when there is a
        checkpoint and no ``variant`` (e.g. ``alpha`` or ``fling_place``; its network and
        views must stay as trained), else of the variant's preset.

        Raises:
            PolicySpecError: One line saying which option is wrong and what it found.
        """
        from funnels.skills.policies import PolicySpecError

        o = parse_options(options)
        try:
            if o.overrides_checkpoint:  # over the checkpoint's own, read once
                return cls(None, o.checkpoint, device=o.device, overrides=o.fields, **o.acting)
            return cls(o.config, o.checkpoint, device=o.device, **o.acting)
        except ValidationError as exc:
            raise PolicySpecError(f"policy 'value_maps': {one_line(exc)}") from None
        except (CheckpointError, ValueError) as exc:  # ValueError: the device (resolve_device)
            raise PolicySpecError(f"policy 'value_maps': {exc}") from None

    def set_model(self, model: FactorisedValueNet) -> None:
        """Use ``model`` (e.g. after a training step) and rebuild the fused inference copy."""
        self.config = model.config
        self.model = model.to(self.device)
        # channels_last: ~30 % less CPU time for the narrow compact net, measured here.
        self._infer = fuse_for_inference(self.model).to(self.device, memory_format=torch.channels_last)

    # -- network
    def evaluate(self, views: np.ndarray) -> np.ndarray:
        """Raw maps (K', 2, 2, R, R) float32 of a (K', C, R, R) view batch, in eval mode."""
        out = []
        with torch.inference_mode():
            for i in range(0, len(views), self.config.batch_size):
                x = torch.from_numpy(np.ascontiguousarray(views[i:i + self.config.batch_size])).to(self.device)
                x = x.contiguous(memory_format=torch.channels_last)
                out.append(self._infer(x).float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, 2, 2, self.config.resolution, self.config.resolution), np.float32)

    # -- acting
    def build_views(self, observation: Observation, target: Pose2D | Sequence[float] | None,
                    mask: np.ndarray) -> ViewStack:
        """The goal-canonical view stack of an observation (see the module docstring)."""
        center, angle = _target_frame(observation, target)
        factor = adaptive_scale_factor(mask, self.config.adaptive_margin) if self.config.adaptive_scale else 1.0
        return build_view_stack(observation.rgb, self.config.view_spec(factor), mask=mask,
                                depth=observation.depth, channels=self.config.channels,
                                center=center, base_angle=-angle)

    def act(self, observation: Observation, target: Pose2D | Sequence[float] | None = None, *,
            primitives: Sequence[str] = PRIMITIVES, refused: Sequence[Action] = (),
            mask: np.ndarray | None = None, feasible: Any = None) -> Fling | PickPlace:
        """Choose and decode the best valid action.

        Args:
            observation: Top-down RGB-D observation.
            target: Goal pose (x, y, theta) in the table frame; None: the table centre, 0.
            primitives: Allowed primitives (``"fling"``, ``"pick_place"``).
            refused: Actions the backend refused on the cloth as it lies now; neither
                they nor actions within ``refused_radius`` of them are offered again.
            mask: Cloth mask; default ``observation.truth["mask"]`` in the sim, else the
                RGB colour mask (:func:`funnels.perception.masks.cloth_mask`).
            feasible: The backend's dry run, ``feasible(action) -> reason | None``: the
                best pixels it refuses are passed over (and their neighbourhoods), up to
                ``max_checks`` dry runs; None offers the argmax unchecked.

        Raises:
            ValueError: No valid pixel (no cloth in view, nothing reachable).
        """
        t0 = time.perf_counter()
        bad = [p for p in primitives if p not in PRIMITIVES]
        if bad:
            raise ValueError(f"unknown primitives {bad}; known: {', '.join(PRIMITIVES)}")
        if mask is None:
            if observation.truth is not None and "mask" in observation.truth:
                mask = np.asarray(observation.truth["mask"], dtype=bool)
            else:
                from funnels.perception.masks import cloth_mask

                mask = cloth_mask(observation.rgb)
        stack = self.build_views(observation, target, mask)
        cloth = stack.lookup(np.asarray(mask, dtype=bool))
        angles = stack.rotations + stack.base_angle
        valid = static_valid_masks(cloth, angles, self.config, primitives)
        t_views = time.perf_counter() - t0
        exclude = {self._issued[a] for a in refused if a in self._issued}
        avoid = [a for a in refused if isinstance(a, (Fling, PickPlace))]
        k_all, r = len(stack), stack.resolution
        maps = np.full((k_all, 2, 2, r, r), np.nan, np.float32)
        done = np.zeros(k_all, bool)

        def points(p: np.ndarray, k: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
            vrc = action_view_pixels(p, rows, cols, self.config)
            pts = lift_view_pixels(stack, np.repeat(k, 2), vrc.reshape(-1, 2), observation)
            return pts.reshape(-1, 2, 3)

        def run(views: np.ndarray) -> None:
            todo = views[~done[views]]
            if todo.size:
                maps[todo] = self.evaluate(stack.views[todo])
                done[todo] = True

        def best(primitive_ok: Sequence[str]) -> Selection | None:
            v = valid & done[None, :, None, None]
            for i, p in enumerate(PRIMITIVES):
                if p not in primitive_ok:
                    v[i] = False
            comb = np.where(v, combine(maps, self.config.alpha).transpose(1, 0, 2, 3), -np.inf)
            return select_action(comb, v, points=points, reachable=self.reachable, exclude=exclude,
                                 reject=near_actions(avoid, self.refused_radius) if avoid else None)

        if self.config.search == "full":
            run(np.arange(k_all))
        else:
            run(coarse_views(self.config))
            seeds = [best([p]) for p in primitives]
            for s in seeds:
                if s is not None:
                    run(neighbour_views(self.config, s.view))
        selection = best(primitives)
        t_net = time.perf_counter() - t0 - t_views
        if selection is None:
            raise ValueError(
                f"no valid pixel for {', '.join(primitives)}: the cloth mask covers "
                f"{int(np.asarray(mask).sum())} px; grasps must be on the cloth, "
                f"{self.config.border_px:g} px (at 128) from the view border and reachable")
        action = decode_action(selection, stack, observation, self.config, target)
        first, passed_over, fallback = (selection, action), 0, None
        while feasible is not None and passed_over < self.max_checks and feasible(action) is not None:
            passed_over += 1
            exclude.add(selection.key)
            avoid.append(action)
            nxt = best(primitives)
            if nxt is None:  # nothing passed the dry run: offer the best, the backend says why
                selection, action = first
                break
            selection, action = nxt, decode_action(nxt, stack, observation, self.config, target)
        else:
            if feasible is not None and 0 < self.max_checks == passed_over:
                # The checks went on one primitive's best region (flings the arms cannot
                # do reached the backend 24 times in the learned fold row, session 40):
                # before its next pixel goes unchecked, each other primitive's best gets one.
                for p in primitives:
                    alt = None if p == selection.primitive else best([p])
                    if alt is None:
                        continue
                    alt_action = decode_action(alt, stack, observation, self.config, target)
                    if feasible(alt_action) is None:
                        selection, action, fallback = alt, alt_action, p
                        break
        self._issued[action] = selection.key
        while len(self._issued) > 32:  # a refusal streak is short (max_refusals)
            self._issued.popitem(last=False)
        self._log(selection, stack, maps, valid, done, t_views, t_net, time.perf_counter() - t0)
        self.last_info["passed_over"] = passed_over
        self.last_info["fallback"] = fallback  # the primitive taken when the checks ran out, or None
        return action

    @staticmethod
    def _view_rgb(stack: ViewStack, k: int) -> np.ndarray | None:
        if "rgb" not in stack.channels:
            return None
        i = sum(CHANNELS[c] for c in stack.channels[: stack.channels.index("rgb")])
        return np.clip(np.rint(stack.views[k, i:i + 3].transpose(1, 2, 0) * 255), 0, 255).astype(np.uint8)

    def _log(self, sel: Selection, stack: ViewStack, maps: np.ndarray, valid: np.ndarray,
             done: np.ndarray, t_views: float, t_net: float, t_all: float) -> None:
        k = sel.view
        comb = combine(maps[k], self.config.alpha)
        entry: dict[str, Any] = {
            "view": k, "rotation": float(stack.rotations[k]), "scale": float(stack.scales[k]),
            "angle": float(stack.rotations[k] + stack.base_angle), "pixel": (sel.row, sel.col),
            "primitive": sel.primitive, "value": sel.value,
            "rgb": self._view_rgb(stack, k),
        }
        for i, p in enumerate(PRIMITIVES):
            entry[p] = {"canonicalization": maps[k, 0, i].copy(), "alignment": maps[k, 1, i].copy(),
                        "combined": comb[i].copy(), "valid": valid[i, k].copy()}
        self.last_maps = entry
        self.last_selection = sel
        self.last_info = {
            "primitive": sel.primitive, "value": sel.value, "view": k,
            "rotation": entry["rotation"], "scale": entry["scale"], "pixel": [sel.row, sel.col],
            "value_c": float(maps[k, 0, PRIMITIVES.index(sel.primitive), sel.row, sel.col]),
            "value_a": float(maps[k, 1, PRIMITIVES.index(sel.primitive), sel.row, sel.col]),
            "views_scored": int(done.sum()), "views": len(stack),
            "seconds": {"views": round(t_views, 4), "network": round(t_net, 4), "total": round(t_all, 4)},
        }
