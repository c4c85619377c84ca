"""What training needs to know of a network family: its inputs, loss, decoding and checkpoint fields.

`CPMTask` (score maps, the paper's weighted L2 on every stage) and `LandmarkTask` (MediaPipe's landmark network:
masked L2 on the 21 coordinates in ROI space, hand presence kept by a small BCE term on upright hands and turned
negatives). `task_from_checkpoint` rebuilds either from a checkpoint dict.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from core.detector.checkpoint import FORMAT, GRAPH_FORMAT, load_weights, parse_cpm
from core.detector.config import DetectorConfig, make_config
from core.detector.graph_model import GraphModel
from core.detector.landmark import LANDMARKS, PRESENCE, SCALE, SIZE
from core.detector.maps import cpm_loss, decode_maps, output_targets
from core.detector.model import CPM

MEDIAPIPE_ARCHS = ("mediapipe", "mediapipe-lite")


class CPMTask:
    fmt = FORMAT
    crop_options: dict = {}

    def __init__(self, model: CPM):
        self.model = model.to(memory_format=torch.channels_last)
        self.config: DetectorConfig = model.config
        self.arch = self.config.arch
        self.input_size = self.config.input_size
        c = self.config
        self._mean = torch.tensor(c.mean).view(1, 3, 1, 1) * 255.0
        self._std = torch.tensor(c.std).view(1, 3, 1, 1) * 255.0

    @classmethod
    def new(cls, arch: str, overrides: dict) -> CPMTask:
        model = CPM(make_config(arch, **{k: v for k, v in overrides.items() if k != "vgg19"}))
        if overrides.get("vgg19"):
            model.load_vgg19(overrides["vgg19"])
        return cls(model)

    def inputs(self, crops: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(crops).permute(0, 3, 1, 2).float()
        return ((x - self._mean) / self._std).contiguous(memory_format=torch.channels_last)

    def loss(self, outs, kp: np.ndarray, w: np.ndarray, positive: np.ndarray, foreground_weight: float = 0.0):
        t, mw = output_targets(torch.from_numpy(kp).float(), torch.from_numpy(w).float(), self.config)
        return cpm_loss(outs, t, mw, foreground_weight, self.config.num_keypoints)

    def decode(self, outs) -> np.ndarray:
        c = self.config
        return decode_maps(outs[-1][:, :c.num_keypoints], c.map_stride, c.input_size)[0]

    def payload(self) -> dict:
        return {"config": self.config.to_dict()}


class LandmarkTask:
    fmt = GRAPH_FORMAT
    input_size = SIZE
    presence_weight = 0.01  # the coordinate loss is in (crop fractions)^2: about 5e-4 at 5 px

    def __init__(self, gm: GraphModel, negatives: float = 0.15, presence_weight: float | None = None,
                 freeze: float = 0.0):
        if gm.task != "hand_landmark":
            raise ValueError(f"{gm.path}: a {gm.task} network cannot be trained as a hand keypoint detector")
        self.gm = gm
        self.model = gm.net
        self.arch = gm.arch
        self.crop_options = {"box_scale": SCALE, "upright": True, "negatives": negatives}
        if presence_weight is not None:
            self.presence_weight = float(presence_weight)
        # Keep the first `freeze` share of the operators' weights as converted (early features stay general).
        params = list(gm.net.params.values())
        for p in params[:round(float(freeze) * len(params))]:
            p.requires_grad_(False)
        g = gm.graph
        self._lm, self._pres = g.output_index(LANDMARKS), g.output_index(PRESENCE)

    def inputs(self, crops: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(crops).float() / 255.0

    def loss(self, outs, kp: np.ndarray, w: np.ndarray, positive: np.ndarray, foreground_weight: float = 0.0):
        n = len(kp)
        pred = outs[self._lm].reshape(n, -1, 3)[..., :2] / SIZE
        target = torch.from_numpy(np.nan_to_num(kp / SIZE)).float()
        weight = torch.from_numpy(w).float()
        coord = (weight * ((pred - target) ** 2).sum(-1)).sum() / weight.sum().clamp(min=1.0)
        pres = outs[self._pres].reshape(n).clamp(1e-6, 1 - 1e-6)
        bce = F.binary_cross_entropy(pres, torch.from_numpy(positive.astype(np.float32)))
        return coord + self.presence_weight * bce, [float(coord.detach()), float(bce.detach())]

    def decode(self, outs) -> np.ndarray:
        o = outs[self._lm]
        return o.reshape(len(o), -1, 3)[..., :2].detach().double().numpy()

    def payload(self) -> dict:
        gm = self.gm
        return {"task": gm.task, "arch": gm.arch, "source": gm.source,
                "template": torch.frombuffer(bytearray(gm.template), dtype=torch.uint8)}


def task_from_checkpoint(ckpt: dict, path, best: bool, options: dict | None = None):
    """The task of a raw checkpoint dict (`load_raw`), with its best (or last) weights; `options` are the landmark
    task's (negatives, presence_weight)."""
    if ckpt["format"] == GRAPH_FORMAT:
        o = options or {}
        return LandmarkTask(GraphModel.from_checkpoint(ckpt, path, best=best), **{k: o[k] for k in (
            "negatives", "presence_weight", "freeze") if k in o})
    ckpt = parse_cpm(ckpt, path)
    model = CPM(ckpt["config"])
    sd = (ckpt.get("best_state_dict") if best else None) or ckpt["state_dict"]
    load_weights(model, sd, path)
    return CPMTask(model)
