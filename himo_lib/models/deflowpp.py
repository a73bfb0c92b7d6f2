"""The 3-frame DeFlow++ network in plain tensor ops (CPU, CUDA and ONNX exportable).

The paper describes the network only as "a three-frame DeFlow backbone" (Sec. V) with no layer
details, so there is nothing to disagree with: the layout follows reference-method.md §5.1 (the
reference code). Layer layout and names follow it so that the reference's Lightning
checkpoint maps onto it with a ``model.`` prefix strip and a GRU Conv1d → Linear squeeze
(:mod:`himo_lib.models.checkpoint`). The two CUDA-only mmcv ops are replaced as in §5.3:

- **voxeliser**: ``floor((p − min)/voxel)``, a bounds mask and a flat pillar index
  ``b·G + iy·nx + ix``; invalid points (outside ``point_cloud_range`` or non-finite) are *kept*
  with weight 0 and a clamped index, so every shape is static in the point count;
- **scatter-mean** (DynamicScatter, average mode): ``scatter_add`` of weighted features and of
  the weights with an expanded index onto a fixed (B·G, C) canvas, divided by ``max(count, 1)``
  (never ``index_add_``: it exports to ScatterElements without ``reduction=add``);
- per-point look-ups of pillar values by plain indexing (ONNX Gather).

Inputs are the three ground-removed frames, all already in pc1's ego frame (the caller moves pc0
and pch1 with the ego motion). The output is the **residual** (non-ego) flow of pc0 in metres over
one sensor period (0.1 s for AV2); points outside the range get exactly 0 (the reference makes no
prediction there; downstream they get pose flow only).

One deliberate difference to the reference, in training only: the reference runs the
embedder's BatchNorm1d once per sample; :meth:`DeFlowPP.forward_batch` normalises over the valid
points of the whole batch (one pass). In eval mode (running statistics) both are identical.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError
from .config import ModelConfig

__all__ = ["DeFlowPP", "parameter_count"]


class ConvWithNorms(nn.Module):
    """Conv2d 3×3 → BatchNorm2d → GELU (reference key names ``conv``, ``batchnorm``)."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride, 1)
        self.batchnorm = nn.BatchNorm2d(c_out)
        self.nonlinearity = nn.GELU()

    def forward(self, x: Tensor) -> Tensor:
        return self.nonlinearity(self.batchnorm(self.conv(x)))


class Upsample2x(nn.Module):
    """Bilinear ×2, align_corners False (no parameters)."""

    def forward(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


class UpsampleSkip(nn.Module):
    """conv1×1 + bilinear ×2 on the coarse input, conv1×1 on the skip, concat, two conv3×3
    with nothing between them (reference keys ``u1_u2.0``, ``u3``, ``u4_u5.{0,1}``)."""

    def __init__(self, coarse_channels: int, latent_channels: int, out_channels: int) -> None:
        super().__init__()
        self.u1_u2 = nn.Sequential(nn.Conv2d(coarse_channels, latent_channels, 1), Upsample2x())
        self.u3 = nn.Conv2d(latent_channels, latent_channels, 1)
        self.u4_u5 = nn.Sequential(nn.Conv2d(2 * latent_channels, out_channels, 3, 1, 1),
                                   nn.Conv2d(out_channels, out_channels, 3, 1, 1))

    def forward(self, coarse: Tensor, skip: Tensor) -> Tensor:
        return self.u4_u5(torch.cat([self.u1_u2(coarse), self.u3(skip)], dim=1))


class UNetThreeFrame(nn.Module):
    """Dense 2-D UNet: a per-frame encoder shared by the frames, features concatenated per scale
    in the order (pch1, pc0, pc1), three upsample-skip steps and a final conv3×3."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        widths = (config.feat_channels, *config.encoder_channels)
        for s in range(3):
            blocks = [ConvWithNorms(widths[s], widths[s + 1], 2)]
            blocks += [ConvWithNorms(widths[s + 1], widths[s + 1], 1)
                       for _ in range(config.encoder_blocks[s] - 1)]
            setattr(self, f"encoder_step_{s + 1}", nn.Sequential(*blocks))
        for s, (c_in, lat, c_out) in enumerate(config.decoder_channels):
            setattr(self, f"decoder_step{s + 1}", UpsampleSkip(c_in, lat, c_out))
        p = config.head_channels
        self.decoder_step4 = nn.Conv2d(p, p, 3, 1, 1)

    def forward(self, images: Sequence[Tensor]) -> Tensor:
        """images: per frame (B, F, ny, nx) in the order (pch1, pc0, pc1) → (B, 3F, ny, nx)."""
        feats = []
        for b in images:
            f1 = self.encoder_step_1(b)
            f2 = self.encoder_step_2(f1)
            f3 = self.encoder_step_3(f2)
            feats.append((b, f1, f2, f3))
        b_s, f1_s, f2_s, f3_s = (torch.cat([f[i] for f in feats], dim=1) for i in range(4))
        s = self.decoder_step1(f3_s, f2_s)
        t = self.decoder_step2(s, f1_s)
        u = self.decoder_step3(t, b_s)
        return self.decoder_step4(u)


class DynamicPillarFeatureNet(nn.Module):
    """Per-point 9-D feature → Linear (no bias) → BatchNorm1d(eps 1e-3, momentum 0.01) → ReLU
    (reference keys ``pfn_layers.0.{0,1}``)."""

    def __init__(self, feat_channels: int) -> None:
        super().__init__()
        self.pfn_layers = nn.ModuleList([nn.Sequential(
            nn.Linear(9, feat_channels, bias=False),
            nn.BatchNorm1d(feat_channels, eps=1e-3, momentum=0.01),
            nn.ReLU())])

    def forward(self, features: Tensor, valid: Tensor) -> Tensor:
        """features (M, 9) float32, valid (M,) bool → (M, F); rows of invalid points are not
        trusted by the caller (weight 0). In training the batch statistics use valid rows only."""
        linear, bn, act = self.pfn_layers[0]
        x = linear(features)
        if self.training and not torch.jit.is_tracing() and not torch.onnx.is_in_onnx_export():
            idx = torch.nonzero(valid).squeeze(1)
            if idx.numel() > 1:
                x = torch.zeros_like(x).index_put((idx,), bn(x[idx]))
            else:  # BatchNorm cannot take batch statistics of < 2 values
                x = F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias,
                                 False, 0.0, bn.eps)
        else:
            x = bn(x)
        return act(x)


class DynamicEmbedder(nn.Module):
    """Pillar embedder shared by all frames (reference ``embedder``)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.feature_net = DynamicPillarFeatureNet(config.feat_channels)


class ConvGRU(nn.Module):
    """GRU with 1×1 gates, written with Linear layers (the reference's Conv1d(k=1) squeezed).

    Concatenation order: [h, x] for z and r, [r·h, x] for q; h ← (1 − z)·h + z·q.
    """

    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.convz = nn.Linear(hidden_dim + input_dim, hidden_dim)
        self.convr = nn.Linear(hidden_dim + input_dim, hidden_dim)
        self.convq = nn.Linear(hidden_dim + input_dim, hidden_dim)

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        """One step (the reference's form, with concatenations)."""
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q

    def iterate(self, h: Tensor, x: Tensor, num_iters: int) -> Tensor:
        """``num_iters`` steps, the same maths as :meth:`forward` but cheaper per point: W·[h, x]
        = W_h·h + (W_x·x + b), the x part is computed once for all steps, and the z and r gates
        share one matrix product (no per-step concatenation of (N, 3P) rows)."""
        hd = self.hidden_dim
        wz, wr, wq = self.convz.weight, self.convr.weight, self.convq.weight
        w_zr_h = torch.cat([wz[:, :hd], wr[:, :hd]], dim=0)                 # (2H, H)
        w_zrq_x = torch.cat([wz[:, hd:], wr[:, hd:], wq[:, hd:]], dim=0)    # (3H, X)
        b_zrq = torch.cat([self.convz.bias, self.convr.bias, self.convq.bias])
        cx = F.linear(x, w_zrq_x, b_zrq)
        cx_zr, cx_q = cx[:, :2 * hd], cx[:, 2 * hd:]
        w_q_h = wq[:, :hd]
        for _ in range(num_iters):
            zr = torch.sigmoid(F.linear(h, w_zr_h) + cx_zr)
            z, r = zr[:, :hd], zr[:, hd:]
            q = torch.tanh(F.linear(r * h, w_q_h) + cx_q)
            h = h + z * (q - h)
        return h


class ConvGRUDecoder(nn.Module):
    """Per-point head: hidden = [stacked input pseudo-images ; UNet output] at the point's
    pillar (2P), x = Linear(3→P)(offset to the pillar centre), GRU iterations, then
    Linear(3P → P/2) → GELU → Linear(P/2 → 3) on [h, x]."""

    def __init__(self, channels: int, num_iters: int) -> None:
        super().__init__()
        self.offset_encoder = nn.Linear(3, channels)
        self.gru = ConvGRU(input_dim=channels, hidden_dim=2 * channels)
        self.decoder = nn.Sequential(nn.Linear(3 * channels, channels // 2), nn.GELU(),
                                     nn.Linear(channels // 2, 3))
        self.num_iters = num_iters

    def forward(self, hidden: Tensor, offsets: Tensor) -> Tensor:
        x = self.offset_encoder(offsets)
        h = self.gru.iterate(hidden, x, self.num_iters)
        return self.decoder(torch.cat([h, x], dim=1))


def _check_points(name: str, t: Tensor) -> Tensor:
    if not isinstance(t, Tensor):
        raise InputError(name, f"expected a torch.Tensor, got {type(t).__name__}",
                         "pass float32 tensors shaped (N, 3)")
    if t.dim() != 2 or t.shape[1] != 3:
        raise InputError(name, f"shape {tuple(t.shape)} is not (N, 3)",
                         "pass xyz only, one row per point")
    if not t.is_floating_point():
        raise InputError(name, f"dtype {t.dtype} is not floating point", "pass float32 xyz")
    return t.to(torch.float32)


class DeFlowPP(nn.Module):
    """DeFlow++ (3 frames): residual scene flow of pc0 from (pc0, pc1, pch1) in pc1's frame.

    Submodules (checkpoint names): ``embedder.feature_net.pfn_layers.0.{0,1}``,
    ``backbone.encoder_step_{1,2,3}.{i}.{conv,batchnorm}``,
    ``backbone.decoder_step{1,2,3}.{u1_u2.0,u3,u4_u5.0,u4_u5.1}``, ``backbone.decoder_step4``,
    ``head.offset_encoder``, ``head.gru.{convz,convr,convq}``, ``head.decoder.{0,2}``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
        self.config = config
        self.embedder = DynamicEmbedder(config)
        self.backbone = UNetThreeFrame(config)
        self.head = ConvGRUDecoder(config.head_channels, config.num_iters)
        r = config.point_cloud_range
        self.register_buffer("_min", torch.tensor(r[:3], dtype=torch.float32), persistent=False)
        self.register_buffer("_voxel", torch.tensor(config.voxel_size, dtype=torch.float32),
                             persistent=False)
        self.register_buffer("_cells", torch.tensor([config.grid_x, config.grid_y, 1],
                                                    dtype=torch.float32), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        """Xavier-uniform Conv2d/Linear with zero bias, BN weight 1 / bias 0; the GRU keeps the
        PyTorch default (= Conv1d(k=1) default: same fan-in, same kaiming-uniform bounds)."""
        gru = set(self.head.gru.modules())
        for m in self.modules():
            if m in gru:
                continue
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    # -- building blocks ---------------------------------------------------------------------
    def _voxelise(self, pts: Tensor, batch: Tensor | None):
        """pts (M,3) float32, batch (M,) int64 or None → (safe xyz, flat index (M,) int64,
        valid (M,) bool, offset to the pillar centre (M,3))."""
        finite = torch.isfinite(pts).all(dim=1)
        safe = torch.where(finite.unsqueeze(1), pts, torch.zeros_like(pts))
        cell = torch.floor((safe - self._min) / self._voxel)
        valid = finite & (cell >= 0).all(dim=1) & (cell < self._cells).all(dim=1)
        cell = torch.minimum(torch.clamp(cell, min=0.0), self._cells - 1)
        # pillar centre: index·voxel + min + voxel/2 (z: one cell, centre = zmin + vz/2)
        offset = safe - (cell * self._voxel + self._min + self._voxel / 2)
        ci = cell.to(torch.int64)
        flat = ci[:, 1] * self.config.grid_x + ci[:, 0]
        if batch is not None:
            flat = flat + batch * (self.config.grid_x * self.config.grid_y)
        safe = torch.where(valid.unsqueeze(1), safe, torch.zeros_like(safe))
        offset = torch.where(valid.unsqueeze(1), offset, torch.zeros_like(offset))
        return safe, flat, valid, offset

    @staticmethod
    def _scatter_sum(values: Tensor, flat: Tensor, size: int) -> Tensor:
        """(M, C) rows summed into (size, C) by ``scatter_add`` with an expanded index."""
        idx = flat.unsqueeze(1).expand(-1, values.shape[1])
        return torch.zeros(size, values.shape[1], dtype=values.dtype,
                           device=values.device).scatter_add(0, idx, values)

    def _embed(self, pts: Tensor, batch: Tensor | None, n_samples: int):
        """One frame of all samples → pseudo-image (B, F, ny, nx) and the voxel info."""
        cfg = self.config
        g = cfg.grid_x * cfg.grid_y * n_samples
        safe, flat, valid, offset = self._voxelise(pts, batch)
        w = valid.to(safe.dtype).unsqueeze(1)
        # one scatter for the point count and the xyz sum (safe is 0 on invalid rows)
        sums = self._scatter_sum(torch.cat([safe, w], dim=1), flat, g)
        count = sums[:, 3:4].clamp(min=1.0)
        mean_xyz = sums[:, :3] / count
        cluster = safe - mean_xyz[flat]
        feat = torch.cat([safe, cluster, offset], dim=1)
        point_feats = self.embedder.feature_net(feat, valid)
        pillars = self._scatter_sum(point_feats * w, flat, g) / count
        image = pillars.reshape(n_samples, cfg.grid_y, cfg.grid_x, -1).permute(0, 3, 1, 2)
        return image.contiguous(), flat, valid, offset

    def _run(self, frames: list[tuple[Tensor, Tensor | None]], n_samples: int) -> Tensor:
        """frames: [(pts, batch ids)] for pc0, pc1, pch1 → flat flow (M0, 3) of pc0's points."""
        (p0, b0), (p1, b1), (ph, bh) = frames
        img_h, _, _, _ = self._embed(ph, bh, n_samples)
        img_0, flat0, valid0, offset0 = self._embed(p0, b0, n_samples)
        img_1, _, _, _ = self._embed(p1, b1, n_samples)
        out = self.backbone([img_h, img_0, img_1])
        both = torch.cat([img_h, img_0, img_1, out], dim=1)  # (B, 2P, ny, nx)
        # (2P, B·G) without copying the canvas for B = 1; Gather per point
        table = both.transpose(0, 1).reshape(both.shape[1], -1)
        hidden = table[:, flat0].t()
        flow = self.head(hidden, offset0)
        return torch.where(valid0.unsqueeze(1), flow, torch.zeros_like(flow))

    # -- public API ----------------------------------------------------------------------------
    def forward(self, pc0: Tensor, pc1: Tensor, pch1: Tensor) -> Tensor:
        """One window. pc0 (N0,3), pc1 (N1,3), pch1 (Nh,3) float32 metres, pc1's ego frame,
        ground removed → residual flow (N0,3) float32 m per sensor period; 0 out of range."""
        if not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()):
            pc0 = _check_points("pc0", pc0)
            pc1 = _check_points("pc1", pc1)
            pch1 = _check_points("pch1", pch1)
        return self._run([(pc0, None), (pc1, None), (pch1, None)], 1)

    def forward_batch(self, samples: Sequence[tuple[Tensor, Tensor, Tensor]]) -> list[Tensor]:
        """B windows (pc0, pc1, pch1) in one pass (canvas with a batch dimension) → B flows,
        each (N0_b, 3); equal to looping :meth:`forward` (eval mode)."""
        if not samples:
            raise InputError("samples", "empty batch", "pass at least one (pc0, pc1, pch1)")
        frames = []
        n0 = []
        for k, name in enumerate(("pc0", "pc1", "pch1")):
            pts, ids = [], []
            for b, sample in enumerate(samples):
                if len(sample) != 3:
                    raise InputError(f"samples[{b}]", f"has {len(sample)} items",
                                     "pass (pc0, pc1, pch1) per sample")
                t = _check_points(f"samples[{b}].{name}", sample[k])
                pts.append(t)
                ids.append(torch.full((t.shape[0],), b, dtype=torch.int64, device=t.device))
                if k == 0:
                    n0.append(t.shape[0])
            frames.append((torch.cat(pts), torch.cat(ids)))
        flow = self._run(frames, len(samples))
        return list(torch.split(flow, n0))


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters (BatchNorm running statistics are buffers, not counted)."""
    return sum(p.numel() for p in model.parameters())
