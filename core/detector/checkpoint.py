"""Checkpoint files: one `torch.save` dict per file, written atomically.

Keys: `format` ("mvboot-cpm"), `version`, `config` (DetectorConfig as a dict), `state_dict` (weights of the last
epoch, possibly fp16), `best_state_dict` (weights of the best validation epoch, or absent when they are the
last ones), `epoch`, `metrics` (a list of per-epoch dicts), and for resuming: `optimizer`, `train_state`, `rng`.
"""

from __future__ import annotations

from pathlib import Path

import torch

from core.detector.config import DetectorConfig
from core.detector.model import CPM
from core.formats.atomic import atomic_path

FORMAT = "mvboot-cpm"
VERSION = 1


GRAPH_FORMAT = "mvboot-graph"  # a converted TFLite network (core.detector.graph_model)


def save_checkpoint(path: str | Path, payload: dict, fmt: str = FORMAT) -> None:
    """Write `payload` (plus format and version) to `path` atomically (a kill never leaves half a file)."""
    with atomic_path(path) as tmp:  # a unique temporary name: concurrent writers never share one
        torch.save({"format": fmt, "version": VERSION, **payload}, tmp)


def checkpoint_format(ckpt: dict) -> str | None:
    return ckpt.get("format") if isinstance(ckpt, dict) else None


def load_raw(path: str | Path, fmt: str | tuple[str, ...] | None = None) -> dict:
    """Read any mvboot checkpoint (of format `fmt` if given); ValueError naming the file if it is missing, corrupt,
    of another format or newer than this code."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - anything unreadable is a bad checkpoint
        # torch's messages run to pages: the first line says what went wrong
        first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
        raise ValueError(f"{path}: not a readable detector checkpoint ({type(exc).__name__}: {first:.200})") from None
    wanted = (fmt,) if isinstance(fmt, str) else (fmt or (FORMAT, GRAPH_FORMAT))
    if checkpoint_format(ckpt) not in wanted:
        raise ValueError(f"{path}: not an mvboot detector checkpoint"
                         + (f" of format {' or '.join(wanted)}" if fmt else ""))
    if int(ckpt.get("version", 0)) > VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt['version']} is newer than this code ({VERSION})")
    return ckpt


def load_checkpoint(path: str | Path) -> dict:
    """Read a CPM checkpoint; ValueError naming the file if it is missing, corrupt or not a CPM checkpoint."""
    return parse_cpm(load_raw(path), path)


def parse_cpm(ckpt: dict, path: str | Path) -> dict:
    """A raw checkpoint dict as a CPM checkpoint (its config as a validated DetectorConfig)."""
    if ckpt["format"] != FORMAT:
        raise ValueError(f"{path}: a converted {ckpt.get('arch', 'graph')} network, not a CPM checkpoint")
    if isinstance(ckpt.get("config"), DetectorConfig):
        return ckpt
    try:
        ckpt["config"] = DetectorConfig.from_dict(ckpt["config"])
        ckpt["config"].validate()
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad detector config in checkpoint ({exc})") from None
    return ckpt


def check_compatible(ckpt: dict, path: str | Path, arch: str | None = None, num_keypoints: int | None = None,
                     input_size: int | None = None) -> None:
    cfg: DetectorConfig = ckpt["config"]
    if arch is not None and cfg.arch != arch:
        raise ValueError(f"{path}: checkpoint is of architecture {cfg.arch!r}, not {arch!r}")
    if num_keypoints is not None and cfg.num_keypoints != num_keypoints:
        raise ValueError(f"{path}: checkpoint predicts {cfg.num_keypoints} keypoints, not {num_keypoints}")
    if input_size is not None and cfg.input_size != input_size:
        raise ValueError(f"{path}: checkpoint takes {cfg.input_size} px inputs, not {input_size}")


def model_from_checkpoint(ckpt: dict, path: str | Path, best: bool = True) -> CPM:
    """Build the network of a loaded checkpoint (fp16 weights are cast back to fp32)."""
    cfg: DetectorConfig = ckpt["config"]
    model = CPM(cfg)
    sd = ckpt.get("best_state_dict") if best and ckpt.get("best_state_dict") is not None else ckpt.get("state_dict")
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: checkpoint holds no weights")
    load_weights(model, sd, path)
    return model


def load_weights(model: CPM, state_dict: dict, path: str | Path) -> None:
    """Load weights into `model`, casting dtypes; ValueError naming the file if the shapes or keys differ."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    if missing or unexpected:
        raise ValueError(f"{path}: weights do not fit the {model.config.arch!r} network "
                         f"({len(missing)} missing, {len(unexpected)} unexpected, e.g. "
                         f"{(missing or unexpected)[0]})")
    for k, v in state_dict.items():
        if own[k].shape != v.shape:
            raise ValueError(f"{path}: {k} has shape {tuple(v.shape)}, the network expects {tuple(own[k].shape)}")
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state_dict.items()})


def export_checkpoint(src: str | Path, dst: str | Path, fp16: bool = True) -> None:
    """Write a small inference-only copy of `src` (best weights, config, metrics; fp16 conv weights if `fp16`)."""
    ckpt = load_checkpoint(src)
    sd = ckpt.get("best_state_dict") or ckpt["state_dict"]
    if fp16:
        # Only the conv weights: batch-norm statistics keep fp32 (tiny variances underflow in fp16).
        sd = {k: (v.half() if v.is_floating_point() and v.ndim >= 2 else v) for k, v in sd.items()}
    save_checkpoint(dst, {"config": ckpt["config"].to_dict(), "state_dict": sd, "epoch": ckpt.get("epoch"),
                          "metrics": ckpt.get("metrics", []), "train_state": {"args": (ckpt.get("train_state") or {})
                                                                               .get("args", {})}})
