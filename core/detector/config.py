"""Detector configurations: `cpu` (the default, small enough to train on two cores) and `paper` (§4)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from core.skeleton import NUM_KEYPOINTS


@dataclass(frozen=True)
class DetectorConfig:
    """Everything that fixes a network's shape and its input/output conventions (stored in checkpoints)."""

    arch: str = "cpu"  # "cpu" | "paper"
    input_size: int = 96  # square crop side in pixels (cpu: 96, at most 128; paper: 368)
    num_keypoints: int = NUM_KEYPOINTS
    stages: int = 3  # T: stage 1 plus T-1 refinement stages
    background: bool = True  # predict a background map as map P
    sigma: float = 1.0  # Gaussian target std in cells of the final maps (stride `map_stride` pixels)
    stride: int = 8  # stride of the features the CPM stages work on
    # Stride of the final maps: None = the stages' own maps (the paper). stride / 2 adds a head that upsamples the
    # last stage's maps and refines them with the stride-4 features: at 96-128 px inputs the hand spans only 5-7
    # cells of a stride-8 map, too coarse to place joints to a few pixels.
    out_stride: int | None = None
    head_channels: int = 48
    feature_channels: int = 128
    # cpu backbone widths (3 stride-2 levels) and stage width
    widths: tuple[int, int, int] = (24, 48, 96)
    stage_channels: int = 96
    # input normalisation (RGB, 0..1 scale): x' = (x / 255 - mean) / std
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    extra: dict = field(default_factory=dict)

    @property
    def num_maps(self) -> int:
        return self.num_keypoints + (1 if self.background else 0)

    @property
    def map_stride(self) -> int:
        """Stride of the final maps (what decoding works at)."""
        return self.out_stride or self.stride

    @property
    def has_head(self) -> bool:
        return self.map_stride != self.stride

    @property
    def map_size(self) -> int:
        """Side of the final maps."""
        return self.input_size // self.map_stride

    @property
    def output_strides(self) -> list[int]:
        """Stride of each map the network returns: the T stages, then the head's maps if any."""
        return [self.stride] * self.stages + ([self.map_stride] if self.has_head else [])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["mean"], d["std"] = list(self.mean), list(self.std)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> DetectorConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown detector config keys: {sorted(unknown)}")
        d = dict(d)
        for k in ("widths", "mean", "std"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def validate(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"unknown detector architecture {self.arch!r}; known: {', '.join(ARCHS)}")
        if self.input_size % self.stride or self.input_size < 2 * self.stride:
            raise ValueError(f"input_size {self.input_size} must be a multiple of the stride {self.stride}")
        if self.arch == "cpu" and self.input_size > 128:
            raise ValueError(f"the cpu architecture takes inputs of at most 128 px, not {self.input_size}")
        if self.stages < 1:
            raise ValueError("a CPM needs at least one stage")
        if self.has_head and (self.arch != "cpu" or 2 * self.map_stride != self.stride):
            raise ValueError(f"out_stride {self.out_stride}: only the cpu architecture has a head, at stride "
                             f"{self.stride // 2}")


ARCHS = ("cpu", "paper")

# ImageNet statistics for the VGG-19 backbone.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def make_config(arch: str = "cpu", **overrides) -> DetectorConfig:
    """The named configuration, with optional field overrides (e.g. `input_size=64` for a quick test)."""
    if arch == "cpu":
        base = dict(arch="cpu", out_stride=4, sigma=1.5)
        base.update(overrides)
        cfg = DetectorConfig(**base)
    elif arch == "paper":
        base = dict(arch="paper", input_size=368, stages=6, mean=_IMAGENET_MEAN, std=_IMAGENET_STD,
                    stage_channels=128)
        base.update(overrides)
        cfg = DetectorConfig(**base)
    else:
        raise ValueError(f"unknown detector architecture {arch!r}; known: {', '.join(ARCHS)}")
    cfg.validate()
    return cfg
