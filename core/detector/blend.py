"""Weight-space blending of a fine-tuned detector with the one it started from (WiSE-FT, Wortsman et al. 2022).

Fine-tuning a network that learned from real photographs on a few hundred bootstrapped labels gains on what those
labels look like and gives up part of its robustness elsewhere (noise, blur, lighting it never saw again). The
straight line between the two weight sets keeps much of both: `blend = (1 − α) · base + α · tuned`, α ∈ (0, 1]
(α = 1 is the fine-tuned network itself). Both checkpoints must hold the same network.
"""

from __future__ import annotations

from pathlib import Path

import torch

from core.detector.checkpoint import load_raw
from core.formats.atomic import atomic_path

_RUN_STATE = ("optimizer", "train_state", "rng", "best_state_dict")  # what only resuming a training run needs


def effective_weights(ckpt: dict, path: str | Path) -> dict[str, torch.Tensor]:
    """The weights a detector loads from a checkpoint: the best validation epoch's, else the last epoch's."""
    sd = ckpt.get("best_state_dict") if ckpt.get("best_state_dict") is not None else ckpt.get("state_dict")
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: checkpoint holds no weights")
    return sd


def blend_weights(base: dict[str, torch.Tensor], tuned: dict[str, torch.Tensor], alpha: float
                  ) -> dict[str, torch.Tensor]:
    """`(1 − alpha) · base + alpha · tuned` for every floating-point tensor (float32); other tensors (counters) are
    the tuned network's. ValueError when the two do not hold the same tensors."""
    if not 0.0 < float(alpha) <= 1.0:
        raise ValueError(f"blend {alpha}: must be in (0, 1] (1 = the fine-tuned weights alone)")
    if set(base) != set(tuned):
        odd = sorted(set(base) ^ set(tuned))
        raise ValueError(f"the two networks differ ({len(odd)} tensors in one only, e.g. {odd[0]})")
    out = {}
    for k, t in tuned.items():
        b = base[k]
        if b.shape != t.shape:
            raise ValueError(f"the two networks differ: {k} has shape {tuple(b.shape)} and {tuple(t.shape)}")
        out[k] = (torch.lerp(b.float(), t.float(), float(alpha)) if t.is_floating_point() else t.clone())
    return out


def blend_checkpoints(base_path: str | Path, tuned_path: str | Path, alpha: float, out: str | Path) -> Path:
    """Write the blend of two checkpoints of one network to `out` (atomically): the tuned checkpoint's metadata
    (format, task, config, metrics) with the blended weights and without its resume state."""
    base, tuned = load_raw(base_path), load_raw(tuned_path)
    if base.get("format") != tuned.get("format"):
        raise ValueError(f"{tuned_path}: a {tuned.get('format')} checkpoint cannot be blended with {base_path}, "
                         f"a {base.get('format')} one")
    try:
        weights = blend_weights(effective_weights(base, base_path), effective_weights(tuned, tuned_path), alpha)
    except ValueError as exc:
        raise ValueError(f"{tuned_path} and {base_path}: {exc}") from None
    payload = {k: v for k, v in tuned.items() if k not in _RUN_STATE}
    payload.update(state_dict=weights, blend={"alpha": float(alpha), "base": str(base_path),
                                              "tuned": str(tuned_path)})
    with atomic_path(out) as tmp:
        torch.save(payload, tmp)
    return Path(out)
