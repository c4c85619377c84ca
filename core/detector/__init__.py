"""Convolutional Pose Machine hand keypoint detector (Simon et al. 2017, §4)."""

import os

# OpenMP threads that spin while they wait collapse torch's throughput when the cores are shared with other jobs
# (measured here at load 4 on 2 cores: 2 threads 54 -> 382 crops/s, 2 -> 87 training samples/s with passive
# waiting). It only takes effect before the process's first `import torch`; an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from core.detector.checkpoint import export_checkpoint, load_checkpoint, save_checkpoint
from core.detector.config import ARCHS, DetectorConfig, make_config
from core.detector.detector import Detector
from core.detector.maps import cpm_loss, decode_maps, make_targets, output_targets
from core.detector.model import CPM, count_macs

__all__ = ["ARCHS", "CPM", "Detector", "DetectorConfig", "count_macs", "cpm_loss", "decode_maps",
           "export_checkpoint", "load_checkpoint", "make_config", "make_targets", "output_targets", "save_checkpoint"]
