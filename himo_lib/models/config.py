"""Typed configuration of the DeFlow++ network (reference-method.md §5.1) with named presets.

No torch here: the configuration is read by the CLI, the estimator and the model files alike.

Presets
-------
``full``
    The reference's DeFlow++ / SeFlow++ network: 0.2 × 0.2 × 6 m pillars over ±51.2 m in x/y and
    −3..3 m in z (a 512² grid), 32 pillar features, encoder stages E1 4 blocks 32→64,
    E2 6 blocks 64→128, E3 6 blocks 128→256, decoder as §5.1, a 2-iteration GRU head;
    exactly 10,264,771 parameters (tested).
``compact``
    Small enough to train and run on a 2-core CPU: 0.4 × 0.4 × 6 m pillars over the same ±51.2 m
    (a 256² grid: 4× fewer cells), 8 pillar features, encoder E1 2 blocks 8→24, E2 2 blocks
    24→48, E3 2 blocks 48→96, the same decoder layout and 2-iteration GRU head: 976,675
    parameters, a ≈ 4 MB file.

    Why these numbers (measured, ONNX Runtime CPU, one thread, CPU seconds of one forward of a
    3-frame window of ~111k points per frame from a simulated AV2-rig urban scene): the
    per-point GRU head, not the UNet, dominates at this grid. Its cost grows with the point count
    and with (3·F)², so F is the lever: F=16 with encoder 32/64/128 took 1.10 s, F=16 with
    16/32/64 0.97 s, F=8 with 32/64/128 0.63 s, F=8 with 24/48/96 (this preset) 0.56 s,
    F=8 with 16/32/64 0.50 s. Two cores halve it (≈ 0.3 s per window, the aim); the encoder is
    kept 3× wider than F (as the reference's 32→64 is 2×) because the UNet is cheap at 256².
    The range stays ±51.2 m so that the same ground-removed input works for both presets; HiMo
    evaluates within 35 m only, so the coarser grid costs accuracy only where it matters less.

Decoder channels are not free settings: as in the reference they follow from the encoder
(3 frames concatenated per scale), see :attr:`ModelConfig.decoder_channels`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from ..errors import ConfigError

__all__ = ["ModelConfig", "PRESETS", "get_preset"]


def _tuple_of(name: str, value: Any, n: int, kind: type) -> tuple:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != n:
        raise ConfigError(f"model config {name!r}: expected {n} numbers, got {value!r} "
                          f"(fix: give a list of {n} {kind.__name__}s)")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"model config {name!r}: {v!r} is not a number "
                              f"(fix: give a list of {n} {kind.__name__}s)")
        if kind is int:
            if float(v) != int(v):
                raise ConfigError(f"model config {name!r}: {v!r} is not an integer")
            out.append(int(v))
        else:
            out.append(float(v))
    return tuple(out)


@dataclass(frozen=True)
class ModelConfig:
    """Network configuration (all lengths in metres).

    voxel_size:        (vx, vy, vz) pillar size; vz must span the whole z range (one z cell).
    point_cloud_range: (xmin, ymin, zmin, xmax, ymax, zmax); points outside get no prediction.
    feat_channels:     pillar feature width F (reference 32).
    encoder_channels:  output widths of the encoder stages E1, E2, E3 (reference 64, 128, 256).
    encoder_blocks:    conv blocks per stage, the stride-2 one included (reference 4, 6, 6).
    num_iters:         GRU iterations of the head (DeFlow++ 2).
    num_frames:        frames per window; only 3 (pch1, pc0, pc1) is supported.
    preset:            the preset's name this config came from ("custom" otherwise).
    """

    voxel_size: tuple[float, float, float] = (0.2, 0.2, 6.0)
    point_cloud_range: tuple[float, float, float, float, float, float] = (
        -51.2, -51.2, -3.0, 51.2, 51.2, 3.0)
    feat_channels: int = 32
    encoder_channels: tuple[int, int, int] = (64, 128, 256)
    encoder_blocks: tuple[int, int, int] = (4, 6, 6)
    num_iters: int = 2
    num_frames: int = 3
    preset: str = "custom"

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        set_("voxel_size", _tuple_of("voxel_size", self.voxel_size, 3, float))
        set_("point_cloud_range", _tuple_of("point_cloud_range", self.point_cloud_range, 6, float))
        set_("encoder_channels", _tuple_of("encoder_channels", self.encoder_channels, 3, int))
        set_("encoder_blocks", _tuple_of("encoder_blocks", self.encoder_blocks, 3, int))
        for name in ("feat_channels", "num_iters", "num_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) and not (
                    isinstance(v, float) and v == int(v)):
                raise ConfigError(f"model config {name!r}: {v!r} is not an integer")
            set_(name, int(v))
        if not isinstance(self.preset, str) or not self.preset:
            raise ConfigError(f"model config 'preset': {self.preset!r} is not a name")

        for i, v in enumerate(self.voxel_size):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"model config 'voxel_size[{i}]': {v} must be a positive "
                                  "size in metres")
        r = self.point_cloud_range
        for i, v in enumerate(r):
            if not math.isfinite(v):
                raise ConfigError(f"model config 'point_cloud_range[{i}]': {v} is not finite")
        for axis, lo, hi in (("x", 0, 3), ("y", 1, 4), ("z", 2, 5)):
            if not r[hi] > r[lo]:
                raise ConfigError(f"model config 'point_cloud_range': {axis} max {r[hi]} must be "
                                  f"greater than {axis} min {r[lo]} (fix: order is "
                                  "xmin, ymin, zmin, xmax, ymax, zmax)")
        for axis, i in (("x", 0), ("y", 1)):
            cells = (r[i + 3] - r[i]) / self.voxel_size[i]
            if abs(cells - round(cells)) > 1e-6 * max(1.0, cells):
                raise ConfigError(f"model config 'voxel_size[{i}]': the {axis} range "
                                  f"{r[i + 3] - r[i]:g} m is not a whole number of "
                                  f"{self.voxel_size[i]:g} m cells (fix: choose a divisor)")
            if round(cells) % 8:
                raise ConfigError(f"model config 'voxel_size[{i}]': the grid has {round(cells)} "
                                  f"{axis} cells; it must be divisible by 8 (three stride-2 "
                                  "stages) (fix: adjust point_cloud_range or voxel_size)")
        if abs(self.voxel_size[2] - (r[5] - r[2])) > 1e-6:
            raise ConfigError(f"model config 'voxel_size[2]': {self.voxel_size[2]:g} m must equal "
                              f"the z range {r[5] - r[2]:g} m (pillars: one z cell) "
                              "(fix: set voxel_size[2] = zmax − zmin)")
        for name in ("feat_channels",):
            if getattr(self, name) < 1:
                raise ConfigError(f"model config {name!r}: must be ≥ 1")
        if self.feat_channels * self.num_frames % 2:
            raise ConfigError("model config 'feat_channels': 3·feat_channels must be even "
                              "(the head's hidden layer is half of it) (fix: use an even number)")
        for name in ("encoder_channels", "encoder_blocks"):
            for i, v in enumerate(getattr(self, name)):
                if v < 1:
                    raise ConfigError(f"model config '{name}[{i}]': {v} must be ≥ 1")
        if self.num_iters < 1:
            raise ConfigError(f"model config 'num_iters': {self.num_iters} must be ≥ 1")
        if self.num_frames != 3:
            raise ConfigError(f"model config 'num_frames': {self.num_frames} is not supported "
                              "(fix: DeFlow++ uses 3 frames: pch1, pc0, pc1)")

    # -- derived sizes -------------------------------------------------------------------------
    @property
    def grid_x(self) -> int:
        """Pillar columns along x."""
        return int(round((self.point_cloud_range[3] - self.point_cloud_range[0])
                         / self.voxel_size[0]))

    @property
    def grid_y(self) -> int:
        """Pillar rows along y."""
        return int(round((self.point_cloud_range[4] - self.point_cloud_range[1])
                         / self.voxel_size[1]))

    @property
    def head_channels(self) -> int:
        """P = frames · F: the stacked input pseudo-image width = the UNet output width."""
        return self.num_frames * self.feat_channels

    @property
    def decoder_channels(self) -> tuple[tuple[int, int, int], ...]:
        """(coarse-in, latent, out) of decoder steps 1-3, as in the reference (3 frames stacked).

        Reference (full): (768, 384, 384), (384, 192, 192), (192, 96, 96).
        """
        k = self.num_frames
        c1, c2, c3 = self.encoder_channels
        f = self.feat_channels
        return ((k * c3, k * c2, k * c2), (k * c2, k * c1, k * c1), (k * c1, k * f, k * f))

    # -- (de)serialisation -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-safe dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Any) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys or invalid values → ConfigError naming them."""
        if not isinstance(d, dict):
            raise ConfigError(f"model config: expected a mapping, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(map(str, d)) - known)
        if unknown:
            raise ConfigError(f"model config: unknown key(s) {', '.join(map(repr, unknown))} "
                              f"(known: {', '.join(sorted(known))})")
        return cls(**d)


PRESETS: dict[str, ModelConfig] = {
    "full": ModelConfig(preset="full"),
    "compact": ModelConfig(
        voxel_size=(0.4, 0.4, 6.0),
        point_cloud_range=(-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
        feat_channels=8,
        encoder_channels=(24, 48, 96),
        encoder_blocks=(2, 2, 2),
        num_iters=2,
        preset="compact",
    ),
}


def get_preset(name: str) -> ModelConfig:
    """The named preset (``full`` or ``compact``); ConfigError listing the names otherwise."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown model preset {name!r} (choose one of: "
                          f"{', '.join(sorted(PRESETS))})") from None
