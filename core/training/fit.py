"""Training detectors (the CPM, MediaPipe's landmark network): samples from any source, augmentation, checkpoints
per epoch, resume, early stopping, a stop on a non-finite loss.

A training set is any sequence of `Sample`s (image, box, keypoints, weights): `load_singles` reads the synthetic
singles layout (docs/conventions.md); the SQLite store can provide its own list later. Everything random is drawn
from generators seeded by `(seed, epoch, sample index)`, so a run is reproducible and a run resumed from its
last checkpoint ends with the same weights as an uninterrupted one (same thread count).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from core.crop import apply_affine, crop_images, crop_matrices, crop_to_image
from core.detector.checkpoint import VERSION as CHECKPOINT_VERSION
from core.detector.checkpoint import load_raw
from core.detector.landmark import upright_angles
from core.evaluate import keypoint_mask, normalized_errors, pck
from core.formats.atomic import atomic_path
from core.samples import TRAIN_SCALE, ImageReadError, Sample, image_problem, iter_eval_batches, load_image, load_singles
from core.training.tasks import MEDIAPIPE_ARCHS, CPMTask, task_from_checkpoint

# Samples live in core.samples; these names stay importable from here, where training uses them.
__all__ = ["TRAIN_SCALE", "ImageReadError", "Sample", "image_problem", "iter_eval_batches", "load_image",
           "load_singles"]

# -- augmentation -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Augment:
    """Random crop geometry and photometric changes (all ranges symmetric unless given as (lo, hi))."""

    scale: tuple[float, float] = (0.85, 1.2)  # box side multiplier, log-uniform
    rotation_deg: float = 30.0
    translate: float = 0.08  # fraction of the box side
    brightness: float = 0.25
    contrast: float = 0.3
    saturation: float = 0.4
    channel_gain: float = 0.1
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.4, 1.5)  # crop pixels
    noise_std: float = 4.0  # grey levels, max
    # Probability of starting from the sample's test-time box (2.2 × hand size) instead of the paper's training box
    # (2.2 × the tight box B): on the synthetic singles B is 0.4-1.0 × the hand size, so test crops show smaller
    # hands than training crops. Mostly test boxes train the detector at the scale it is run at (7 epochs on 3,000
    # singles: PCK@0.2 0.708 on easy test views with 0.9 and scale 0.85-1.2, 0.679 with 0.5 and 0.8-1.3).
    test_box_prob: float = 0.9
    jpeg_prob: float = 0.0  # re-encode the crop as JPEG (quality jpeg_quality) with this probability
    jpeg_quality: tuple[int, int] = (40, 95)


NO_AUGMENT = None


class CropSet:
    """Turns samples into network inputs: crops `(B, S, S, 3)` uint8, keypoints in crop pixels, weights.

    Decoded images (and their half-resolution versions where crops shrink them more than 2×) are cached in memory
    up to `cache_mb`.
    """

    def __init__(self, samples: Sequence[Sample], input_size: int, seed: int = 0, augment: Augment | None = None,
                 cache_mb: float = 2048.0, box_scale: float = 1.0, upright: bool = False, negatives: float = 0.0):
        self.samples = samples
        self.size = int(input_size)
        self.seed = int(seed)
        self.augment = augment
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: dict[tuple[int, int], np.ndarray] = {}
        self._cached_bytes = 0
        # For networks trained on upright hands (MediaPipe's landmark model): crops of `box_scale` × the box, turned
        # so wrist -> middle MCP points up, and a share `negatives` of crops turned a further 90-270 degrees as
        # examples without an upright hand (their keypoint weights are 0 and `positive` is False).
        self.box_scale = float(box_scale)
        self.upright = bool(upright)
        self.negatives = float(negatives)

    def __len__(self) -> int:
        return len(self.samples)

    def image(self, i: int, factor: int = 1) -> np.ndarray:
        """The image of sample i, shrunk `factor` (a power of 2) times by area averaging; cached."""
        key = (i, factor)
        if key in self._cache:
            return self._cache[key]
        if factor == 1:
            s = self.samples[i]
            img = load_image(s.image, s.name)
        else:
            big = self.image(i, factor // 2)
            h, w = big.shape[:2]
            img = cv2.resize(big[: h - h % 2, : w - w % 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        if self._cached_bytes + img.nbytes <= self.cache_bytes:
            self._cache[key] = img
            self._cached_bytes += img.nbytes
        return img

    def item(self, i: int, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Crop `(S, S, 3)`, keypoints `(P, 2)` in crop pixels and weights `(P,)` of sample i in `epoch`."""
        crop, kp, w, _, _ = self._item(i, epoch)
        return crop, kp, w

    def _item(self, i: int, epoch: int):
        s = self.samples[i]
        box = s.box.copy()
        angle = 0.0
        positive = True
        aug = self.augment
        rng = np.random.default_rng([self.seed, epoch, i]) if aug is not None else None
        if self.upright:
            box = s.test_box.copy()
            angle = float(upright_angles(s.keypoints[None])[0])
        if aug is not None:
            if not self.upright and rng.uniform() < aug.test_box_prob:
                box = s.test_box.copy()
            lo, hi = aug.scale
            box[2] *= math.exp(rng.uniform(math.log(lo), math.log(hi)))
            box[:2] += rng.uniform(-aug.translate, aug.translate, 2) * box[2] * self.box_scale
            angle += rng.uniform(-aug.rotation_deg, aug.rotation_deg)
            if self.negatives and rng.uniform() < self.negatives:
                angle += 90.0 * rng.integers(1, 4)
                positive = False
        box[2] *= self.box_scale
        M = crop_matrices(box[None], self.size, mirror=np.array([s.hand == "left"]), angle_deg=angle)
        # Sample from the coarsest pyramid level that the crop does not enlarge (a mip-map: it then shrinks that
        # level by less than 2x, cheap and anti-aliased). Level f has pixel centres x = f·x_f + (f - 1)/2,
        # composed into the map exactly.
        f = 1
        while self.size * 2 * f <= box[2] and f < 8:
            f *= 2
        img = self.image(i, f)
        Mi = M
        if f != 1:
            Mi = M.copy()
            Mi[:, :, 2] += M[:, :, :2] @ np.full(2, (f - 1) / 2.0)
            Mi[:, :, :2] *= f
        crop = crop_images([img], Mi, self.size)[0]
        kp = apply_affine(M, s.keypoints[None])[0]
        if aug is not None:
            crop = _photometric(crop, rng, aug)
        return crop, kp, s.weights * positive, M[0], positive

    def batch(self, indices: Sequence[int], epoch: int) -> Batch:
        items = [self._item(int(i), epoch) for i in indices]
        return Batch(*(np.stack([it[k] for it in items]) for k in range(5)))


@dataclass
class Batch:
    """Network inputs for B samples: crops `(B, S, S, 3)` uint8, keypoints `(B, P, 2)` in crop pixels, weights
    `(B, P)`, image -> crop maps `(B, 2, 3)`, and `positive` `(B,)` (False for the turned negatives)."""

    crops: np.ndarray
    keypoints: np.ndarray
    weights: np.ndarray
    matrices: np.ndarray
    positive: np.ndarray


_NOISE_BANK = np.random.default_rng(12345).standard_normal((192, 192, 3)).astype(np.float32)


def _photometric(crop: np.ndarray, rng: np.random.Generator, aug: Augment) -> np.ndarray:
    """Saturation, contrast, brightness and channel gains as one 3×4 colour matrix; blur; Gaussian noise."""
    sat = 1.0 + rng.uniform(-aug.saturation, aug.saturation)
    con = 1.0 + rng.uniform(-aug.contrast, aug.contrast)
    bri = 1.0 + rng.uniform(-aug.brightness, aug.brightness)
    gain = 1.0 + rng.uniform(-aug.channel_gain, aug.channel_gain, 3)
    m = float(crop.mean())
    S = sat * np.eye(3) + (1.0 - sat) / 3.0 * np.ones((3, 3))
    A = (gain * bri)[:, None] * (con * S)
    b = gain * bri * (1.0 - con) * m + 0.5
    x = cv2.transform(crop, np.concatenate([A, b[:, None]], axis=1))
    if rng.uniform() < aug.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(*aug.blur_sigma)))
    if aug.noise_std > 0:
        n = crop.shape[0]
        bank = _NOISE_BANK
        if n <= bank.shape[0]:
            oy, ox = rng.integers(0, bank.shape[0] - n + 1, 2)
            noise = bank[oy:oy + n, ox:ox + n]
        else:
            noise = rng.standard_normal(crop.shape, dtype=np.float32)
        x = np.clip(x.astype(np.float32) + noise * rng.uniform(0, aug.noise_std), 0, 255).astype(np.uint8)
    if aug.jpeg_prob and rng.uniform() < aug.jpeg_prob:
        ok, enc = cv2.imencode(".jpg", x, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(*aug.jpeg_quality))])
        x = cv2.imdecode(enc, cv2.IMREAD_UNCHANGED) if ok else x
    return x


# -- training -----------------------------------------------------------------------------------------------------
@dataclass
class TrainConfig:
    arch: str | None = None  # None: "cpu", or the architecture of `init`
    epochs: int = 10
    batch_size: int = 8  # small batches: more updates per sample, which is what a CPU budget buys
    lr: float = 2e-3
    min_lr_ratio: float = 0.02  # cosine decay to lr × this over all epochs
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    # Pixel weight 1 + k·target on the keypoint maps: k = 10 learns ~2x faster here (PCK@0.2 0.54 vs 0.46 on
    # the test singles after 2 epochs); k = 0 is the paper's plain weighted L2.
    foreground_weight: float = 10.0
    val_fraction: float = 0.1
    patience: int | None = None  # early stopping: epochs without a better validation score
    seed: int = 0
    threads: int | None = None
    # Stop after the last epoch that fits, and anneal the learning rate by the clock as well as by the step count
    # (whichever is further along), so a time-limited run ends with its schedule completed on any machine.
    time_limit_s: float | None = None
    augment: Augment | None = field(default_factory=Augment)
    # CPM: DetectorConfig overrides, e.g. {"input_size": 96}, "vgg19": path; landmark network: "negatives",
    # "presence_weight" (core.training.tasks.LandmarkTask)
    model: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["augment"] = None if self.augment is None else asdict(self.augment)
        return d


# Fine-tuning a pretrained network wants small steps: the CPM's 2e-3 (it trains from scratch) wrecks MediaPipe's
# weights. Its crops are upright, so rotations stay small; JPEG re-encoding as on real video.
ARCH_DEFAULTS: dict[str, dict] = {a: {"lr": 2e-4, "batch_size": 16, "warmup_steps": 50, "weight_decay": 0.0,
                                      "augment": Augment(rotation_deg=20.0, jpeg_prob=0.3)}
                                  for a in ("mediapipe", "mediapipe-lite")}


def train_config_for(network: str | None, **overrides) -> TrainConfig:
    """A TrainConfig with the defaults for training a `network` architecture, then `overrides` (None ignored)."""
    return TrainConfig(**{**ARCH_DEFAULTS.get(network or "", {}), **{k: v for k, v in overrides.items()
                                                                      if v is not None}})


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic train/validation split of `n` samples."""
    perm = np.random.default_rng([seed, 7919]).permutation(n)
    n_val = 0 if val_fraction <= 0 or n < 2 else min(n - 1, max(1, round(val_fraction * n)))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def lr_at(step: int, total: int, cfg: TrainConfig, time_frac: float = 0.0) -> float:
    """Linear warm-up, then cosine decay over the steps or over `time_frac` of the time limit, whichever is ahead."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    frac = min(1.0, max((step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps), time_frac))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))


def _check_arch(task, path, arch: str | None) -> None:
    if arch is not None and task.arch != arch:
        raise ValueError(f"{path}: checkpoint is of architecture {task.arch!r}, not {arch!r}")


def validate(task, dataset: CropSet, indices: np.ndarray, batch_size: int = 64) -> dict:
    """Validation loss and PCK@0.1/0.2 (normalised by each sample's `norm`) on un-augmented crops."""
    if len(indices) == 0:
        return {}
    model = task.model
    model.eval()
    losses, errs, masks = [], [], []
    with torch.inference_mode():
        for i in range(0, len(indices), batch_size):
            idx = indices[i:i + batch_size]
            b = dataset.batch(idx, epoch=0)
            outs = model(task.inputs(b.crops))
            losses.append(float(task.loss(outs, b.keypoints, b.weights, b.positive)[0]) * len(idx))
            samples = [dataset.samples[int(j)] for j in idx]
            gt = np.stack([s.keypoints for s in samples])
            errs.append(normalized_errors(crop_to_image(task.decode(outs), b.matrices), gt,
                                          np.array([s.norm for s in samples])))
            masks.append(keypoint_mask(gt, np.stack([s.weights for s in samples])))
    model.train()
    e, m = np.concatenate(errs), np.concatenate(masks)
    return {"val_loss": sum(losses) / len(indices), "val_pck@0.1": pck(e, 0.1, m), "val_pck@0.2": pck(e, 0.2, m),
            "val_mean_normalized_error": float(e[m].mean()) if m.any() else float("nan")}


def _write_checkpoint(out: Path, payload: dict, fmt: str) -> None:
    """The epoch's checkpoint through a unique temporary name in its folder: two runs writing the same `out` never
    share a temporary file, and a kill leaves the previous epoch's checkpoint whole."""
    with atomic_path(out) as tmp:
        torch.save({"format": fmt, "version": CHECKPOINT_VERSION, **payload}, tmp)  # as save_checkpoint writes it


class TrainingDiverged(ValueError):
    """The loss stopped being finite; the checkpoint on disk keeps the last finite epoch."""


# What training reports after every step and epoch (loss, rate, metrics): a log of the run, richer than progress.
TrainingLog = Callable[[dict], None]


def _epoch_batches(order: np.ndarray, steps: int, bs: int) -> list[np.ndarray]:
    """The sample indices of each of an epoch's `steps` batches of `bs`, the last taking the rest (at least two
    where the set has two: batch norm needs them)."""
    out = []
    for b in range(steps):
        idx = order[b * bs:(b + 1) * bs] if b < steps - 1 else order[b * bs:]
        if len(idx) < 2 and len(order) >= 2:
            idx = order[-2:]
        out.append(idx)
    return out


def train(samples: Sequence[Sample], out: str | Path, config: TrainConfig | None = None, *,
          val_samples: Sequence[Sample] | None = None, log: TrainingLog | None = None, resume: bool = False,
          init: str | Path | None = None, overwrite: bool = False) -> dict:
    """Train a detector (a CPM, or MediaPipe's landmark network from `init`) on `samples`, writing a checkpoint to
    `out` after every epoch; returns the run's summary.

    - `val_samples` None: a `val_fraction` of `samples` is held out (deterministic under the seed).
    - `resume`: continue the run saved in `out` (after a kill), from its last finished epoch.
    - `init`: fine-tune from the weights (and configuration) of another checkpoint.
    - `log(info)` is called after every step (`info["kind"] == "step"`) and epoch (`"epoch"`).
    The checkpoint keeps the last weights (for resuming) and the best ones by validation PCK@0.2 (for use).
    """
    cfg = config or TrainConfig()
    out = Path(out)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    if val_samples is None:
        train_idx, val_idx = split_indices(len(samples), cfg.val_fraction, cfg.seed)
        all_samples = list(samples)
    else:
        all_samples = list(samples) + list(val_samples)
        train_idx = np.arange(len(samples))
        val_idx = np.arange(len(samples), len(all_samples))
    if len(train_idx) == 0:
        raise ValueError("no training samples")

    state = {"epoch": 0, "step": 0, "best_score": -math.inf, "best_epoch": 0, "bad_epochs": 0, "elapsed_s": 0.0,
             "seed": cfg.seed, "n_train": int(len(train_idx)), "n_val": int(len(val_idx)), "stopped": None,
             "args": cfg.to_dict()}
    metrics: list[dict] = []
    best_sd = prev_sd = None
    if resume and out.exists():
        ckpt = load_raw(out)
        task = task_from_checkpoint(ckpt, out, best=False, options=cfg.model)
        _check_arch(task, out, cfg.arch)
        prev = ckpt.get("train_state") or {}
        if prev.get("seed") != cfg.seed or prev.get("n_train") != len(train_idx):
            raise ValueError(f"{out}: cannot resume: it was trained with seed {prev.get('seed')} on "
                             f"{prev.get('n_train')} samples, not seed {cfg.seed} on {len(train_idx)}")
        state.update({k: prev[k] for k in ("epoch", "step", "best_score", "best_epoch", "bad_epochs", "elapsed_s")
                      if k in prev})
        metrics = list(ckpt.get("metrics") or [])
        best_sd = ckpt.get("best_state_dict")
        prev_sd = ckpt["state_dict"]
        opt_state = ckpt.get("optimizer")
        if prev.get("stopped") == "early":
            state["stopped"] = "early"
    else:
        if out.exists() and not overwrite:
            raise FileExistsError(f"{out}: exists; resume it or choose another output (or overwrite)")
        opt_state = None
        torch.manual_seed(cfg.seed)
        if init is not None:
            task = task_from_checkpoint(load_raw(init), init, best=True, options=cfg.model)
            _check_arch(task, init, cfg.arch)
            state["init"] = str(init)
        elif (cfg.arch or "cpu") in MEDIAPIPE_ARCHS:
            raise ValueError(f"arch {cfg.arch!r} is fine-tuned from its converted weights: pass init (the "
                             f"checkpoint that `mvboot models fetch mediapipe` writes)")
        else:
            task = CPMTask.new(cfg.arch or "cpu", cfg.model)
    model = task.model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.lr,
                            weight_decay=cfg.weight_decay)
    if opt_state is not None:
        opt.load_state_dict(opt_state)

    train_set = CropSet(all_samples, task.input_size, cfg.seed, cfg.augment, **task.crop_options)
    val_set = CropSet(all_samples, task.input_size, cfg.seed, None, **{**task.crop_options, "negatives": 0.0})
    bs = int(cfg.batch_size)
    steps_per_epoch = max(1, len(train_idx) // bs) if len(train_idx) >= 2 * bs else max(1, math.ceil(len(train_idx)
                                                                                                      / bs))
    total_steps = steps_per_epoch * cfg.epochs
    first = cfg.epochs + 1 if state["stopped"] == "early" else int(state["epoch"]) + 1
    loader = ThreadPoolExecutor(1, thread_name_prefix="mvboot-batches")
    try:
        for epoch in range(first, cfg.epochs + 1):
            t0 = time.perf_counter()
            order = np.random.default_rng([cfg.seed, epoch]).permutation(train_idx)
            loss_sum, n_seen, stage_sums = 0.0, 0, None
            batches = _epoch_batches(order, steps_per_epoch, bs)
            # The next batch is read, cropped and augmented in a thread while this one trains (both cores busy); each
            # item's randomness is seeded by (seed, epoch, sample), so the result does not depend on the overlap.
            pending = loader.submit(train_set.batch, batches[0], epoch)
            for b in range(steps_per_epoch):
                idx = batches[b]
                time_frac = 0.0
                if cfg.time_limit_s:
                    time_frac = (state["elapsed_s"] + time.perf_counter() - t0) / cfg.time_limit_s
                lr = lr_at(state["step"], total_steps, cfg, time_frac)
                for g in opt.param_groups:
                    g["lr"] = lr
                bt = pending.result()
                if b + 1 < steps_per_epoch:
                    pending = loader.submit(train_set.batch, batches[b + 1], epoch)
                outs = model(task.inputs(bt.crops))
                loss, per_stage = task.loss(outs, bt.keypoints, bt.weights, bt.positive, cfg.foreground_weight)
                if not torch.isfinite(loss):
                    bad = float(loss.detach())
                    raise TrainingDiverged(f"{out}: training loss became {bad} at epoch {epoch}, step {b + 1}; "
                                           f"stopped (the checkpoint keeps epoch {state['epoch']}; try a lower lr)")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                state["step"] += 1
                loss_sum += float(loss.detach()) * len(idx)
                n_seen += len(idx)
                stage_sums = per_stage if stage_sums is None else [a + s for a, s in zip(stage_sums, per_stage,
                                                                                         strict=True)]
                if log:
                    log({"kind": "step", "epoch": epoch, "epochs": cfg.epochs, "step": b + 1,
                              "steps": steps_per_epoch, "loss": float(loss.detach()), "lr": lr,
                              "samples_per_s": n_seen / max(1e-9, time.perf_counter() - t0)})
            train_time = time.perf_counter() - t0
            m = {"epoch": epoch, "train_loss": loss_sum / max(1, n_seen), "lr": lr,
                 "train_stage_loss": [s / steps_per_epoch for s in stage_sums],
                 "train_samples_per_s": n_seen / max(1e-9, train_time)}
            m.update(validate(task, val_set, val_idx))
            m["epoch_s"] = time.perf_counter() - t0
            state["elapsed_s"] += m["epoch_s"]
            metrics.append(m)
            score = m.get("val_pck@0.2", -m["train_loss"])
            score = -math.inf if score is None or not math.isfinite(score) else score
            is_best = score > state["best_score"] + 1e-12 or state["best_epoch"] == 0
            if is_best:
                state.update(best_score=score, best_epoch=epoch, bad_epochs=0)
                best_sd = None
            else:
                state["bad_epochs"] += 1
                if best_sd is None:  # the previous epoch was the best: keep its weights
                    best_sd = prev_sd
            state["epoch"] = epoch
            stop = None
            if cfg.patience is not None and state["bad_epochs"] >= cfg.patience:
                stop = "early"
            elif cfg.time_limit_s is not None and state["elapsed_s"] + m["epoch_s"] > cfg.time_limit_s \
                    and epoch < cfg.epochs:
                stop = "time"
            state["stopped"] = stop
            cur_sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
            _write_checkpoint(out, {**task.payload(), "state_dict": cur_sd, "best_state_dict": best_sd,
                                    "epoch": epoch, "metrics": metrics, "optimizer": opt.state_dict(),
                                    "train_state": state}, task.fmt)
            prev_sd = cur_sd
            if log:
                log({"kind": "epoch", "epoch": epoch, "epochs": cfg.epochs, "metrics": m, "best": is_best,
                          "stopped": stop})
            if stop:
                break
    finally:
        loader.shutdown(wait=True, cancel_futures=True)
    return {"out": str(out), "epochs_done": int(state["epoch"]), "best_epoch": int(state["best_epoch"]),
            "best_score": state["best_score"], "stopped": state["stopped"], "elapsed_s": state["elapsed_s"],
            "metrics": metrics, "config": task.payload().get("config", {"arch": task.arch})}
