"""A value-map policy's settings, and a tree's ``value_maps`` options checked, without
torch: ``funnels validate`` and a tree's load check them here, so validating a tree that
names a learned policy does not import torch (3-4 s; the network is built at run time,
:mod:`funnels.skills.policies.value_maps`)."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from funnels.perception.views import CHANNELS, ViewSpec

_PAPER_ROTATIONS = tuple(-180.0 + 22.5 * i for i in range(16))
_PAPER_SCALES = (0.75, 1.0, 1.5, 2.0, 2.5, 3.0)
_PAPER_ENCODER = (32, 64, 128, 256, 256)
_PAPER_DECODER = (128, 64, 32, 32)
_COMPACT_ENCODER = (8, 16, 32, 64, 64)
_COMPACT_DECODER = (32, 16, 8, 8)


class ValueMapConfig(BaseModel):
    """Network, views, search and decoding of a value-map policy (paper values default).

    Attributes:
        category: Garment category the weights are for (checked on load).
        encoder_channels: Channels per U-Net level; each level after the first max-pools.
        decoder_channels: Channels per up-step (one fewer than encoder levels).
        rotations: View rotations, degrees (counter-clockwise as displayed).
        scales: View zooms.
        resolution: View side, pixels (divisible by 2 ** (levels - 1)).
        channels: Image channels fed to the net ("rgb", "mask", "depth"); the 2 grid
            channels are always appended.
        adaptive_scale: Multiply the scales by :func:`adaptive_scale_factor` of the mask.
        adaptive_margin: Field of view at scale 1 in tight-crop units (adaptive only).
        search: "full" scores every view; "coarse_to_fine" scores every
            ``coarse_rotation_stride``-th rotation x ``coarse_scale_stride``-th scale, then
            the views within ``refine_radius`` grid steps of each primitive's best.
        alpha: Alignment weight: combined = (1 - alpha) V_C + alpha V_A (paper 0.6; the
            public implementation weights alignment 0.35).
        fling_half_width_px: Grasp offset from the pixel along the row, at 128 px.
        place_offset_px: Pick&place (d_row, d_col) from pick to place, at 128 px.
        border_px: Minimum distance of a chosen pixel from the view border, at 128 px.
        fling_rotation_limit: Largest |total view angle| (deg) a fling may use; None: any.
        fling_place: Where a fling lays the cloth: "grasped" (released where it was
            grasped, swung towards the view's up) or "target" (the paper's Aligned-Fling:
            swung towards the target's top, released ``fling_place_offset`` behind it).
        fling_place_offset: With "target": metres from the target position, against the
            swing, at which the grasp line's midpoint is released.
        fling_height: Fling lift height handed to the backend, metres.
        pick_place_lift: Pick&place lift height, metres.
        batch_size: Views per network call (bounds memory, not results).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    category: str = "shirt"
    encoder_channels: tuple[int, ...] = _PAPER_ENCODER
    decoder_channels: tuple[int, ...] = _PAPER_DECODER
    rotations: tuple[float, ...] = _PAPER_ROTATIONS
    scales: tuple[float, ...] = _PAPER_SCALES
    resolution: int = 128
    channels: tuple[str, ...] = ("rgb",)
    adaptive_scale: bool = False
    adaptive_margin: float = Field(1.5, gt=0)
    search: Literal["full", "coarse_to_fine"] = "full"
    coarse_rotation_stride: int = Field(2, ge=1)
    coarse_scale_stride: int = Field(2, ge=1)
    refine_radius: int = Field(1, ge=0)
    alpha: float = Field(0.6, ge=0.0, le=1.0)
    fling_half_width_px: float = Field(16.0, gt=0)
    place_offset_px: tuple[float, float] = (0.0, 10.0)
    border_px: float = Field(16.0, ge=0)
    fling_rotation_limit: float | None = Field(90.0, ge=0.0)
    fling_place: Literal["grasped", "target"] = "grasped"
    fling_place_offset: float = 0.1
    fling_height: float = 0.7
    pick_place_lift: float = 0.25
    batch_size: int = Field(32, ge=1)

    @model_validator(mode="after")
    def _consistent(self) -> ValueMapConfig:
        if len(self.decoder_channels) != len(self.encoder_channels) - 1:
            raise ValueError(
                f"decoder_channels needs {len(self.encoder_channels) - 1} entries for "
                f"{len(self.encoder_channels)} encoder levels, got {len(self.decoder_channels)}"
            )
        stride = 2 ** (len(self.encoder_channels) - 1)
        if self.resolution % stride:
            raise ValueError(f"resolution {self.resolution} is not divisible by {stride} "
                             f"({len(self.encoder_channels)} U-Net levels)")
        unknown = [c for c in self.channels if c not in CHANNELS]
        if unknown:
            raise ValueError(f"unknown channels {unknown}; known: {sorted(CHANNELS)}")
        if not self.rotations or not self.scales:
            raise ValueError("rotations and scales must not be empty")
        return self

    # -- presets
    @classmethod
    def paper(cls, **overrides: Any) -> ValueMapConfig:
        """The paper: U-Net 32-64-128-256-256 / 128-64-32-32, 96 views of 128 px, full search."""
        return cls(**overrides)

    @classmethod
    def implementation(cls, **overrides: Any) -> ValueMapConfig:
        """The public implementation's views: 17 rotations x {1..3} x adaptive factor, alpha 0.35."""
        base = dict(rotations=tuple(float(r) for r in np.linspace(-180, 180, 17)),
                    scales=(1.0, 1.5, 2.0, 2.5, 3.0), adaptive_scale=True, alpha=0.35)
        return cls(**{**base, **overrides})

    @classmethod
    def compact(cls, **overrides: Any) -> ValueMapConfig:
        """CPU-sized: U-Net 8-16-32-64-64 / 32-16-8-8, the paper's 96 views at 64 px,
        coarse-to-fine search (8 x 3 views, then at most 2 x 8 around the best)."""
        base = dict(encoder_channels=_COMPACT_ENCODER, decoder_channels=_COMPACT_DECODER,
                    resolution=64, search="coarse_to_fine")
        return cls(**{**base, **overrides})

    # -- derived
    @property
    def variant(self) -> str:
        """"paper", "compact" or "custom", from the network's channels."""
        net = (self.encoder_channels, self.decoder_channels)
        if net == (_PAPER_ENCODER, _PAPER_DECODER):
            return "paper"
        if net == (_COMPACT_ENCODER, _COMPACT_DECODER):
            return "compact"
        return "custom"

    @property
    def in_channels(self) -> int:
        return sum(CHANNELS[c] for c in self.channels) + 2

    def px(self, at_128: float) -> int:
        """A pixel distance given at 128 px, at this resolution, in whole pixels."""
        return int(round(at_128 * self.resolution / 128.0))

    def view_spec(self, adaptive_factor: float = 1.0) -> ViewSpec:
        scales = tuple(s * adaptive_factor for s in self.scales) if self.adaptive_scale else self.scales
        return ViewSpec(tuple(self.rotations), tuple(scales), self.resolution)


ACTING_OPTIONS = ("refused_radius", "max_checks")
VARIANTS: dict[str, Callable[..., ValueMapConfig]] = {
    "paper": ValueMapConfig.paper, "compact": ValueMapConfig.compact, "implementation": ValueMapConfig.implementation}


#: torch's device types (``torch.device`` accepts these, each alone or with ":N"); spelled
#: out so a tree is checked without importing torch (tests/test_value_maps.py checks
#: the two agree).
DEVICE_TYPES = ("cpu", "cuda", "mps", "xpu", "hip", "ipu", "hpu", "mtia", "maia", "xla", "lazy", "meta",
                "vulkan", "ve", "fpga", "opengl", "opencl", "ideep", "privateuseone")
_DEVICE = re.compile(rf"({'|'.join(DEVICE_TYPES)})(:(0|[1-9][0-9]*))?")


def check_device(name: Any) -> None:
    """Refuse a ``device`` that is not "auto", "cpu", "cuda", "cuda:N", ... (ValueError).
    The spelling only: a tree or config written on a laptop may name the robot PC's GPU."""
    if name == "auto":
        return
    if isinstance(name, bool) or not isinstance(name, str) or not _DEVICE.fullmatch(name):
        raise ValueError(f"expected auto, cpu, cuda or cuda:N, found {name!r}")


@dataclass
class ValueMapOptions:
    """A tree's value_maps options, checked (see :meth:`ValueMapPolicy.from_options`)."""

    checkpoint: Path | None
    device: str
    acting: dict[str, Any]
    fields: dict[str, Any]  # ValueMapConfig overrides
    config: ValueMapConfig | None  # built from a variant; None: the checkpoint's (or compact)

    @property
    def overrides_checkpoint(self) -> bool:
        return self.config is None and self.checkpoint is not None and bool(self.fields)


def parse_options(options: Mapping[str, Any] | None) -> ValueMapOptions:
    """A tree's value_maps options, checked short of reading the checkpoint (what a tree's
    load and ``funnels validate`` refuse): unknown options, bad values, an unknown variant,
    a checkpoint file that is not there. Raises :class:`PolicySpecError`, one line."""
    from funnels.skills import resolve_checkpoint_path
    from funnels.skills.policies import PolicySpecError

    def refuse(msg: str) -> PolicySpecError:
        return PolicySpecError(f"policy 'value_maps': {msg}")

    if options is not None and not isinstance(options, Mapping):
        raise refuse(f"expected a mapping of options, found {options!r}")
    opts = dict(options or {})
    checkpoint, device = opts.pop("checkpoint", None), opts.pop("device", "cpu")
    try:
        check_device(device)
    except ValueError as exc:
        raise refuse(f"device: {exc}") from None
    acting = {k: opts.pop(k) for k in ACTING_OPTIONS if k in opts}
    for k, v in acting.items():
        kinds = (int,) if k == "max_checks" else (int, float)
        if isinstance(v, bool) or not isinstance(v, kinds) or v < 0:
            what = "a whole number" if k == "max_checks" else "a number"
            raise refuse(f"{k} must be {what} >= 0, found {v!r}")
    variant = opts.pop("variant", None)
    if variant is not None and variant not in VARIANTS:
        raise refuse(f"unknown variant {variant!r} (known: {', '.join(VARIANTS)})")
    unknown = [k for k in opts if k not in ValueMapConfig.model_fields]
    if unknown:
        known = ", ".join(["checkpoint", "variant", "device", *ACTING_OPTIONS, "or a ValueMapConfig field"])
        raise refuse(f"unknown option {unknown[0]!r} (known: {known})")
    if checkpoint is not None:
        if not isinstance(checkpoint, (str, os.PathLike)) or not str(checkpoint):
            raise refuse(f"checkpoint must be a file path, found {checkpoint!r}")
        checkpoint = resolve_checkpoint_path(checkpoint)
        if not checkpoint.is_file():
            raise refuse(f"checkpoint {checkpoint}: no such file (nor a shipped one of that name)")
    config = None
    if variant is not None or (opts and checkpoint is None):
        try:
            config = VARIANTS[variant or "paper"](**opts)
        except ValidationError as exc:
            raise refuse(one_line(exc)) from None
    for k, v in opts.items() if config is None else ():
        # Over the checkpoint's stored config, read later: each value checked alone here.
        info = ValueMapConfig.model_fields[k]
        try:
            kind = Annotated[(info.annotation, *info.metadata)] if info.metadata else info.annotation
            TypeAdapter(kind).validate_python(v)
        except ValidationError as exc:
            raise refuse(one_line(exc, prefix=k)) from None
    return ValueMapOptions(checkpoint, str(device), acting, opts, config)


def one_line(exc: ValidationError, prefix: str = "") -> str:
    """A pydantic error as one line: ``field: message, found X`` per problem."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in (prefix, *err["loc"]) if x != "")
        found = f", found {err['input']!r}" if "input" in err and not isinstance(err["input"], dict) else ""
        msg = err["msg"].removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}{found}" if loc else msg)
    return "; ".join(parts)
