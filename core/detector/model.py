"""Convolutional Pose Machines (Wei et al. 2016) as modified by Simon et al. 2017, §4, in plain torch.

backbone → 128-channel features F at stride 8 → stage 1 predicts the score maps S¹ → stages t = 2..T predict
Sᵗ from F ⊕ Sᵗ⁻¹. Every stage's maps are returned so that every stage is supervised.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from core.detector.config import DetectorConfig


def _cbr(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """conv → batch norm → ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, padding=dilation * (k // 2), dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def _cr(cin: int, cout: int, k: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, padding=k // 2), nn.ReLU(inplace=True)]


# VGG-19 `features` up to conv4_4 (+ its ReLU), with torchvision's indices so its state dict loads as is.
_VGG19_TO_CONV4_4 = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512]


def _vgg19_features() -> nn.Sequential:
    layers: list[nn.Module] = []
    cin = 3
    for v in _VGG19_TO_CONV4_4:
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += _cr(cin, int(v), 3)
            cin = int(v)
    return nn.Sequential(*layers)


class CPM(nn.Module):
    """A Convolutional Pose Machine for one configuration; `forward` returns the maps of every stage."""

    def __init__(self, config: DetectorConfig):
        super().__init__()
        config.validate()
        self.config = config
        P, C = config.num_maps, config.feature_channels
        if config.arch == "paper":
            self.features = _vgg19_features()
            self.neck = nn.Sequential(*_cr(512, 256, 3), *_cr(256, C, 3))
            self.stage1 = nn.Sequential(*_cr(C, 512, 1), nn.Conv2d(512, P, 1))
            sc = config.stage_channels
            self.refine = nn.ModuleList(
                nn.Sequential(*_cr(C + P, sc, 7), *[m for _ in range(4) for m in _cr(sc, sc, 7)],
                              *_cr(sc, sc, 1), nn.Conv2d(sc, P, 1))
                for _ in range(config.stages - 1))
        else:
            w1, w2, w3 = config.widths
            self.features = nn.Sequential(
                _cbr(3, w1, stride=2), _cbr(w1, w2, stride=2), _cbr(w2, w2),
                _cbr(w2, w3, stride=2), _cbr(w3, w3), _cbr(w3, w3))
            self.neck = _cbr(w3, C)
            sc = config.stage_channels
            self.stage1 = nn.Sequential(_cbr(C, sc), _cbr(sc, sc), nn.Conv2d(sc, P, 1))
            # Refinement stages see a wide context cheaply: 3x3 kernels with growing dilation instead of 7x7.
            self.refine = nn.ModuleList(
                nn.Sequential(_cbr(C + P, sc), _cbr(sc, sc, dilation=2), _cbr(sc, sc, dilation=4),
                              _cbr(sc, sc, k=1), nn.Conv2d(sc, P, 1))
                for _ in range(config.stages - 1))
            if config.has_head:
                hc = config.head_channels
                self.head = nn.Sequential(_cbr(w2 + P, hc), _cbr(hc, hc), _cbr(hc, hc, dilation=2),
                                          nn.Conv2d(hc, P, 1))
                nn.init.zeros_(self.head[-1].weight)  # starts as plain upsampling
                nn.init.zeros_(self.head[-1].bias)

    # features[:_STRIDE4_END] ends at stride 4 (the cpu backbone's second level), where the head takes its features
    _STRIDE4_END = 3

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Maps of every stage `(N, P[+1], S/8, S/8)`, then the head's `(N, P[+1], S/4, S/4)` if it has one."""
        head = getattr(self, "head", None)
        if head is None:
            f4 = None
            f = self.neck(self.features(x))
        else:
            f4 = self.features[:self._STRIDE4_END](x)
            f = self.neck(self.features[self._STRIDE4_END:](f4))
        s = self.stage1(f)
        out = [s]
        for stage in self.refine:
            s = stage(torch.cat([f, s], dim=1))
            out.append(s)
        if head is not None:
            # The head predicts a correction to the upsampled last-stage maps: the stages keep the global layout
            # (which joint is where), the head only sharpens it locally. Predicting the maps from scratch at
            # stride 4 placed joints finer but made more gross errors (PCK@0.2 0.68 vs 0.76 in 10 minutes).
            up = F.interpolate(s, size=f4.shape[-2:], mode="bilinear", align_corners=False)
            out.append(up + head(torch.cat([f4, up], dim=1)))
        return out

    def load_vgg19(self, path: str | Path) -> int:
        """Initialise the backbone from a local VGG-19 state dict (torchvision key names `features.N.*`).

        Returns the number of tensors loaded; raises ValueError naming the file if it does not fit.
        """
        if self.config.arch != "paper":
            raise ValueError("VGG-19 weights only fit the paper architecture")
        path = Path(path)
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any failure to read is a bad file
            raise ValueError(f"{path}: cannot read VGG-19 weights ({exc})") from None
        if isinstance(sd, dict) and "state_dict" in sd:
            sd = sd["state_dict"]
        own = self.features.state_dict()
        picked = {}
        for key, value in sd.items():
            k = key[len("features."):] if key.startswith("features.") else None
            if k is None or k not in own:
                continue
            if own[k].shape != value.shape:
                raise ValueError(f"{path}: {key} has shape {tuple(value.shape)}, expected {tuple(own[k].shape)}")
            picked[k] = value
        if len(picked) != len(own):
            raise ValueError(f"{path}: found {len(picked)} of the {len(own)} VGG-19 conv1_1..conv4_4 tensors")
        self.features.load_state_dict(picked)
        return len(picked)


def count_macs(model: nn.Module, input_size: int) -> int:
    """Multiply-accumulates of the convolutions for one input image."""
    total = 0

    def hook(m: nn.Module, _inp, out: torch.Tensor) -> None:
        nonlocal total
        if isinstance(m, nn.Conv2d):
            total += out[0].numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            model(torch.zeros(1, 3, input_size, input_size))
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    return total
