"""Fine-tuning a detector on labelled samples: `fit` (the training loop, its configuration and augmentation, the
per-epoch checkpoints a rerun resumes from) and `tasks` (what each architecture is trained as: the CPM's belief maps,
MediaPipe's landmark regression). The loop's public names are importable from here."""

from core.training.fit import (
    NO_AUGMENT,
    Augment,
    CropSet,
    ImageReadError,
    Sample,
    TrainConfig,
    TrainingDiverged,
    image_problem,
    load_image,
    load_singles,
    split_indices,
    train,
    train_config_for,
)

__all__ = [
    "NO_AUGMENT", "Augment", "CropSet", "ImageReadError", "Sample", "TrainConfig", "TrainingDiverged",
    "image_problem", "load_image", "load_singles", "split_indices", "train", "train_config_for",
]
