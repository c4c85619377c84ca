"""Convolutional Pose Machine hand keypoint detector (Simon et al. 2017, §4)."""

from core.detector.checkpoint import export_checkpoint, load_checkpoint, save_checkpoint
from core.detector.config import ARCHS, DetectorConfig, make_config
from core.detector.detector import Detector
from core.detector.maps import cpm_loss, decode_maps, make_targets
from core.detector.model import CPM, count_macs

__all__ = ["ARCHS", "CPM", "Detector", "DetectorConfig", "count_macs", "cpm_loss", "decode_maps",
           "export_checkpoint", "load_checkpoint", "make_config", "make_targets", "save_checkpoint"]
