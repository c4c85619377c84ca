import numpy as np
import pytest
import torch

from core.detector import Detector, load_checkpoint
from core.detector.toydata import make_stick_singles
from core.training import Augment, CropSet, Sample, TrainConfig, load_singles, split_indices, train


@pytest.fixture(scope="module")
def singles(tmp_path_factory):
    return make_stick_singles(tmp_path_factory.mktemp("singles"), 24, seed=3, size=64)


def _cfg(**kw):
    base = dict(epochs=2, batch_size=8, threads=1, model={"input_size": 32, "widths": (8, 16, 16),
                                                          "feature_channels": 32, "stage_channels": 16},
                warmup_steps=2)
    base.update(kw)
    return TrainConfig(**base)


def test_load_singles_and_samples(singles):
    s = load_singles(singles)
    assert len(s) == 24 and s[0].keypoints.shape == (21, 2)
    assert s[0].norm == pytest.approx(s[0].meta["hand_size_px"])
    assert s[0].test_box[2] == pytest.approx(2.2 * s[0].norm)
    assert {x.hand for x in s} == {"left", "right"}
    with pytest.raises(FileNotFoundError, match="labels.json"):
        load_singles(singles / "images")
    kp = np.full((21, 2), np.nan)
    kp[:3] = [[1, 2], [3, 4], [5, 9]]
    x = Sample(np.zeros((10, 10, 3), np.uint8), kp)
    assert x.weights.sum() == 3 and x.box[2] == pytest.approx(2.2 * 7)


def test_augmentation_is_deterministic_and_keeps_keypoints_on_the_hand(singles):
    s = load_singles(singles)
    ds = CropSet(s, 64, seed=5, augment=Augment())
    c1, k1, _ = ds.item(3, epoch=1)
    c2, k2, _ = ds.item(3, epoch=1)
    c3, k3, _ = ds.item(3, epoch=2)
    assert np.array_equal(c1, c2) and np.array_equal(k1, k2)
    assert not np.array_equal(k1, k3)
    plain = CropSet(s, 64, augment=None)
    crop, kp, _ = plain.item(0, epoch=0)
    # the wrist is drawn grey (200, 200, 200) by core.draw: the crop is bright there
    x, y = np.round(kp[0]).astype(int)
    assert crop[y - 1:y + 2, x - 1:x + 2].mean() > 150


def test_corrupt_image_error_names_the_file(singles, tmp_path):
    s = load_singles(singles)
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg")
    s[0].image = bad
    with pytest.raises(ValueError, match="bad.jpg"):
        CropSet(s, 32).item(0, 0)


def test_tiny_overfit(tmp_path, singles):
    s = load_singles(singles)[:4]
    res = train(s, tmp_path / "o.pt", _cfg(epochs=30, batch_size=4, val_fraction=0, augment=None, lr=5e-3))
    losses = [m["train_loss"] for m in res["metrics"]]
    assert losses[-1] < 0.25 * losses[0]


def test_resume_equals_uninterrupted_run(tmp_path, singles):
    s = load_singles(singles)
    events = []
    full = train(s, tmp_path / "full.pt", _cfg(epochs=2), log=events.append)
    assert [e["kind"] for e in events].count("epoch") == 2 and events[0]["kind"] == "step"
    train(s, tmp_path / "part.pt", _cfg(epochs=1))
    resumed = train(s, tmp_path / "part.pt", _cfg(epochs=2), resume=True)
    a = load_checkpoint(tmp_path / "full.pt")
    b = load_checkpoint(tmp_path / "part.pt")
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    assert resumed["metrics"][-1]["train_loss"] == full["metrics"][-1]["train_loss"]
    assert len(b["metrics"]) == 2 and "optimizer" in b and b["epoch"] == 2
    with pytest.raises(FileExistsError, match="full.pt"):
        train(s, tmp_path / "full.pt", _cfg(epochs=2))
    with pytest.raises(ValueError, match="seed"):
        train(s, tmp_path / "full.pt", _cfg(epochs=3, seed=9), resume=True)
    with pytest.raises(ValueError, match="architecture"):
        train(s, tmp_path / "full.pt", _cfg(epochs=3, arch="paper"), resume=True)


def test_early_stopping_fine_tuning_and_validation_split(tmp_path, singles):
    s = load_singles(singles)
    tr, va = split_indices(len(s), 0.25, seed=0)
    assert len(va) == 6 and not set(tr) & set(va)
    res = train(s, tmp_path / "es.pt", _cfg(epochs=5, lr=0.0, patience=1, val_fraction=0.25))
    assert res["stopped"] == "early" and res["epochs_done"] < 5  # lr 0: only batch-norm statistics move
    assert "val_pck@0.2" in res["metrics"][0]
    ft = train(s, tmp_path / "ft.pt", _cfg(epochs=1, lr=0.0, model={}), init=tmp_path / "es.pt")
    a, b = load_checkpoint(tmp_path / "es.pt"), load_checkpoint(tmp_path / "ft.pt")
    assert ft["config"]["widths"] == [8, 16, 16]
    for k in a["state_dict"]:
        if "running" not in k and "num_batches" not in k:
            assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    det = Detector.load(tmp_path / "ft.pt")
    assert det.input_size == 32


def test_time_limit_anneals_the_learning_rate_by_the_clock():
    from core.training.fit import lr_at

    cfg = TrainConfig(lr=1.0, min_lr_ratio=0.0, warmup_steps=0, time_limit_s=100.0)
    # halfway through the steps but 90 % through the time: the clock wins
    assert lr_at(50, 100, cfg, time_frac=0.9) == pytest.approx(0.5 * (1 + np.cos(np.pi * 0.9)))
    assert lr_at(50, 100, cfg, time_frac=0.1) == pytest.approx(0.5)
    assert lr_at(10, 100, cfg, time_frac=1.5) == pytest.approx(0.0)


def test_time_limited_run_ends_with_a_small_learning_rate(tmp_path, singles):
    s = load_singles(singles)
    res = train(s, tmp_path / "t.pt", _cfg(epochs=1000, time_limit_s=3.0, min_lr_ratio=0.0, val_fraction=0))
    assert res["stopped"] == "time" and res["epochs_done"] < 1000
    assert res["metrics"][-1]["lr"] < 0.35 * 2e-3  # the schedule was mostly done when the time ran out
