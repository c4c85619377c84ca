"""Confidence maps: Gaussian targets, the weighted L2 loss, and decoding maps into keypoints.

Map geometry: output cell j (stride s) covers crop pixels s·j .. s·j + s - 1, so its centre is crop pixel
s·j + (s - 1)/2, i.e. crop pixel u ↔ cell (u + 0.5)/s - 0.5 — the same convention as bicubic upsampling with
`align_corners=False`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

_CUBIC_A = -0.75  # torch / OpenCV bicubic kernel


def crop_to_cell(u: torch.Tensor | np.ndarray, stride: int):
    return (u + 0.5) / stride - 0.5


def make_targets(keypoints: torch.Tensor, weights: torch.Tensor, map_size: int, stride: int, sigma: float,
                 background: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian target maps `(N, P[+1], h, w)` and per-map weights `(N, P[+1])`.

    `keypoints (N, P, 2)` are crop pixels (NaN = missing), `weights (N, P)` 0 for missing keypoints. The background
    map is 1 - max over keypoints; its weight is the smallest keypoint weight of the sample (a missing keypoint
    would make it wrong).
    """
    kp = keypoints.float()
    w = weights.float() * torch.isfinite(kp).all(-1).float()
    g = crop_to_cell(torch.nan_to_num(kp, nan=-1e4), stride)  # (N, P, 2) in cells
    grid = torch.arange(map_size, dtype=torch.float32)
    dx = (grid[None, None, :] - g[..., 0:1]) ** 2  # (N, P, w)
    dy = (grid[None, None, :] - g[..., 1:2]) ** 2  # (N, P, h)
    t = torch.exp(-(dy[..., :, None] + dx[..., None, :]) / (2.0 * sigma * sigma))
    t = t * (w > 0).float()[..., None, None]
    if background:
        bg = 1.0 - t.max(dim=1, keepdim=True).values
        t = torch.cat([t, bg], dim=1)
        w = torch.cat([w, w.min(dim=1, keepdim=True).values], dim=1)
    return t, w


def output_targets(keypoints: torch.Tensor, weights: torch.Tensor, config) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Targets for every map a CPM of `config` returns (`config.output_strides`), and the per-map weights.

    All targets have the same Gaussian in crop pixels (`config.sigma` cells of the final maps).
    """
    sigma_px = config.sigma * config.map_stride
    by_stride: dict[int, torch.Tensor] = {}
    mw = None
    for s in sorted(set(config.output_strides)):
        by_stride[s], mw = make_targets(keypoints, weights, config.input_size // s, s, sigma_px / s,
                                        config.background)
    return [by_stride[s] for s in config.output_strides], mw


def cpm_loss(outputs: list[torch.Tensor], targets: torch.Tensor | list[torch.Tensor], map_weights: torch.Tensor,
             foreground_weight: float = 0.0, num_keypoints: int | None = None) -> tuple[torch.Tensor, list[float]]:
    """Weighted L2 summed over maps and pixels, averaged over the batch, summed over stages (every stage supervised).

    `targets` is one tensor for all outputs or a list with one per output (maps of different sizes).
    Maps with weight 0 (missing keypoints) contribute nothing. `foreground_weight` k > 0 additionally weights the
    pixels of the first `num_keypoints` maps (all if None) by 1 + k·target; the paper's loss is k = 0.
    Returns the total and the per-stage values.
    """
    tlist = list(targets) if isinstance(targets, (list, tuple)) else [targets] * len(outputs)
    if len(tlist) != len(outputs):
        raise ValueError(f"{len(tlist)} targets for {len(outputs)} outputs")
    n = tlist[0].shape[0]
    weighted: dict[int, torch.Tensor] = {}

    def pixel_weights(t: torch.Tensor) -> torch.Tensor:
        key = id(t)
        if key not in weighted:
            wm = map_weights[..., None, None]
            if foreground_weight:
                P = t.shape[1] if num_keypoints is None else num_keypoints
                boost = torch.ones_like(t)
                boost[:, :P] += foreground_weight * t[:, :P]
                wm = wm * boost
            weighted[key] = wm
        return weighted[key]

    per_stage = [0.5 * (pixel_weights(t) * (o - t) ** 2).sum() / n for o, t in zip(outputs, tlist, strict=True)]
    return torch.stack(per_stage).sum(), [float(v.detach()) for v in per_stage]


def _cubic_weights(t: np.ndarray) -> np.ndarray:
    """(…, 4) bicubic tap weights for fractional offsets t in [0, 1)."""
    a = _CUBIC_A

    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    return np.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)


_WINDOW_CACHE: dict[int, tuple[torch.Tensor, np.ndarray]] = {}
_PATCH_R = 3  # coarse cells either side of the coarse arg-max


def _window(stride: int) -> tuple[torch.Tensor, np.ndarray]:
    """Interpolation matrix (L, 7) from a 7-cell patch centred on cell c to fine offsets o = u - s·c, and o."""
    if stride not in _WINDOW_CACHE:
        offs = np.arange(-stride, 2 * stride)  # fine pixels whose source lies within ±1.5 cells of c
        src = (offs + 0.5) / stride - 0.5
        fl = np.floor(src).astype(int)
        w = _cubic_weights(src - fl)
        W = np.zeros((len(offs), 2 * _PATCH_R + 1))
        for i in range(len(offs)):
            for k in range(4):
                W[i, fl[i] - 1 + k + _PATCH_R] += w[i, k]
        _WINDOW_CACHE[stride] = (torch.tensor(W, dtype=torch.float32), offs)
    return _WINDOW_CACHE[stride]


def decode_maps(maps: torch.Tensor | np.ndarray, stride: int, crop_size: int, refine: bool = True
                ) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints `(N, P, 2)` in crop pixels and confidences `(N, P)` in [0, 1] from score maps `(N, P, h, w)`.

    Equivalent to upsampling each map bicubically to the crop (`align_corners=False`) and taking the arg-max
    pixel, but evaluates the upsampled map only within ±1.5 cells of the coarse arg-max (the upsampled maximum of
    a unimodal map always lies there), which is far cheaper. `refine` adds a sub-pixel offset from a parabola
    through the arg-max and its neighbours. The confidence is the upsampled value at the arg-max, clipped to [0, 1].
    Runs in numpy (single-threaded: these arrays are too small to gain from threads).
    """
    if isinstance(maps, torch.Tensor):
        maps = maps.detach().float().cpu().numpy()
    maps = np.asarray(maps, dtype=np.float32)
    n, p, h, w = maps.shape
    flat = maps.reshape(n * p, h, w)
    Wt, offs = _window(stride)
    W = Wt.numpy()
    L = len(offs)
    idx = flat.reshape(n * p, -1).argmax(axis=1)
    cy, cx = idx // w, idx % w
    R = _PATCH_R
    padded = np.pad(flat, ((0, 0), (R, R), (R, R)), mode="edge")
    ar = np.arange(2 * R + 1)
    r = np.arange(n * p)
    patch = padded[r[:, None, None], (cy[:, None] + ar)[:, :, None], (cx[:, None] + ar)[:, None, :]]  # (NP, 7, 7)
    vals = np.matmul(np.matmul(W[None], patch), W.T[None])  # (NP, L, L) upsampled values at fine offsets
    uy = stride * cy[:, None] + offs[None]  # (NP, L) fine pixel rows
    ux = stride * cx[:, None] + offs[None]
    inside = ((uy >= 0) & (uy < crop_size))[:, :, None] & ((ux >= 0) & (ux < crop_size))[:, None, :]
    vals = np.where(inside, vals, -np.inf)
    best = vals.reshape(n * p, -1).argmax(axis=1)
    by, bx = best // L, best % L
    conf = vals[r, by, bx].astype(np.float64)
    y = uy[r, by].astype(np.float64)
    x = ux[r, bx].astype(np.float64)
    if refine:
        def offset(c, lo, hi):
            ok = np.isfinite(lo) & np.isfinite(hi)
            lo, hi = np.where(ok, lo, c), np.where(ok, hi, c)
            den = lo - 2 * c + hi
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.where(den < -1e-12, 0.5 * (lo - hi) / den, 0.0)
            return np.clip(d, -0.5, 0.5)

        def at(yy, xx, ok):
            return np.where(ok, vals[r, np.clip(yy, 0, L - 1), np.clip(xx, 0, L - 1)], -np.inf)

        x = x + offset(conf, at(by, bx - 1, bx > 0), at(by, bx + 1, bx < L - 1))
        y = y + offset(conf, at(by - 1, bx, by > 0), at(by + 1, bx, by < L - 1))
    xy = np.stack([x, y], axis=-1).reshape(n, p, 2)
    return xy, np.clip(conf, 0.0, 1.0).reshape(n, p)


def decode_maps_full(maps: torch.Tensor, crop_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference decoder: full bicubic upsampling to the crop and integer arg-max (slow; for tests)."""
    up = F.interpolate(maps.detach().float(), size=(crop_size, crop_size), mode="bicubic", align_corners=False)
    n, p = up.shape[:2]
    flat = up.reshape(n, p, -1)
    conf, idx = flat.max(dim=-1)
    xy = torch.stack([idx % crop_size, idx // crop_size], dim=-1).numpy().astype(np.float64)
    return xy, conf.clamp(0.0, 1.0).numpy().astype(np.float64)
