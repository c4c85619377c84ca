import numpy as np
import pytest
import torch
from torch import nn

from core.crop import crop_matrices, crop_to_image
from core.detector import (
    CPM,
    Detector,
    cpm_loss,
    decode_maps,
    export_checkpoint,
    make_config,
    make_targets,
    output_targets,
)
from core.detector.checkpoint import save_checkpoint
from core.detector.maps import decode_maps_full


def _ckpt(path, model):
    save_checkpoint(path, {"config": model.config.to_dict(), "state_dict": model.state_dict(), "epoch": 1,
                           "metrics": []})
    return path


def test_forward_shapes_cpu_and_paper():
    torch.manual_seed(0)
    cpu = CPM(make_config("cpu"))
    assert cpu.config.input_size == 96
    outs = cpu(torch.zeros(2, 3, 96, 96))
    # T stage maps at stride 8, then the head's maps at stride 4
    assert len(outs) == cpu.config.stages + 1 and all(o.shape == (2, 22, 12, 12) for o in outs[:-1])
    assert outs[-1].shape == (2, 22, 24, 24) and cpu.config.output_strides == [8, 8, 8, 4]
    outs = CPM(make_config("cpu", input_size=128))(torch.zeros(1, 3, 128, 128))
    assert outs[-1].shape == (1, 22, 32, 32)
    plain = CPM(make_config("cpu", out_stride=None))
    outs = plain(torch.zeros(1, 3, 96, 96))
    assert len(outs) == 3 and outs[-1].shape == (1, 22, 12, 12) and not hasattr(plain, "head")
    paper = CPM(make_config("paper", input_size=64))
    outs = paper(torch.zeros(1, 3, 64, 64))
    assert len(outs) == 6 and all(o.shape == (1, 22, 8, 8) for o in outs)
    assert make_config("paper").input_size == 368
    with pytest.raises(ValueError):
        make_config("cpu", input_size=160)
    with pytest.raises(ValueError):
        make_config("resnet")


def test_targets_peak_at_keypoints_and_missing_keypoints_get_zero_weight():
    kp = torch.tensor([[[35.5, 67.5], [float("nan"), float("nan")]]])
    t, w = make_targets(kp, torch.ones(1, 2), 16, 8, 1.0, background=True)
    assert t.shape == (1, 3, 16, 16)
    assert t[0, 0].argmax() == 8 * 16 + 4  # cell (x 4, y 8): crop pixel 8j + 3.5
    assert float(t[0, 0].max()) == pytest.approx(1.0)
    assert w.tolist() == [[1.0, 0.0, 0.0]] and float(t[0, 1].abs().max()) == 0.0


def test_loss_ignores_zero_weight_keypoints():
    torch.manual_seed(0)
    kp = torch.rand(3, 21, 2) * 128
    w = torch.ones(3, 21)
    w[:, [2, 7]] = 0
    t, mw = make_targets(kp, w, 16, 8, 1.0, background=False)
    pred = [torch.randn(3, 21, 16, 16, requires_grad=True) for _ in range(2)]
    loss, per_stage = cpm_loss(pred, t, mw)
    assert len(per_stage) == 2
    loss.backward()
    assert float(pred[0].grad[:, [2, 7]].abs().max()) == 0.0 and float(pred[0].grad[:, 3].abs().max()) > 0
    changed = [p.detach().clone() for p in pred]
    for p in changed:
        p[:, [2, 7]] += 100.0
    assert float(cpm_loss(changed, t, mw)[0]) == pytest.approx(float(loss.detach()))
    assert float(cpm_loss([t[:, :21]], t, mw)[0]) == 0.0
    fg, _ = cpm_loss(pred, t, mw, foreground_weight=5.0)
    assert float(fg.detach()) > float(loss.detach())
    assert float(cpm_loss(changed, t, mw, foreground_weight=5.0)[0]) == pytest.approx(float(fg.detach()))


def test_head_targets_match_each_output_and_train_the_head():
    cfg = make_config("cpu", input_size=64)
    kp = torch.tensor([[[21.5, 37.5]] * 21])
    targets, mw = output_targets(kp, torch.ones(1, 21), cfg)
    assert [t.shape[-1] for t in targets] == [8, 8, 8, 16] and mw.shape == (1, 22)
    assert targets[0] is targets[1]  # one tensor per resolution
    # the same Gaussian in crop pixels: the fine peak at cell (21.5 + 0.5) / 4 - 0.5 = 5, the coarse at 2.25
    assert int(targets[-1][0, 0].argmax()) == 9 * 16 + 5
    assert float(targets[-1][0, 0].max()) == pytest.approx(1.0)
    model = CPM(cfg)
    outs = model(torch.zeros(1, 3, 64, 64))
    loss, per_stage = cpm_loss(outs, targets, mw)
    assert len(per_stage) == 4
    loss.backward()
    assert float(model.head[-1].weight.grad.abs().max()) > 0  # zero-initialised: the head starts as upsampling
    np.testing.assert_allclose(outs[-1].detach().numpy(), torch.nn.functional.interpolate(
        outs[-2], size=(16, 16), mode="bilinear", align_corners=False).detach().numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="targets"):
        cpm_loss(outs, targets[:2], mw)


def test_checkpoints_without_a_head_still_load(tmp_path):
    """Checkpoints written before the head existed have no `out_stride`: they load as stride-8 networks."""
    torch.manual_seed(0)
    plain = CPM(make_config("cpu", input_size=32, out_stride=None, sigma=1.0))
    d = plain.config.to_dict()
    d.pop("out_stride"), d.pop("head_channels")
    path = tmp_path / "old.pt"
    save_checkpoint(path, {"config": d, "state_dict": plain.state_dict()})
    det = Detector.load(path)
    assert det.config.map_stride == 8 and not det.config.has_head
    with pytest.raises(ValueError, match="out_stride"):
        make_config("paper", out_stride=4)


def test_decoder_at_the_head_stride_recovers_subcell_positions():
    kp = torch.rand(3, 21, 2, generator=torch.Generator().manual_seed(3)) * 80 + 8
    t, _ = make_targets(kp, torch.ones(3, 21), 24, 4, 1.5, background=False)
    a, _ = decode_maps(t, 4, 96, refine=False)
    b, _ = decode_maps_full(t, 96)
    np.testing.assert_array_equal(a, b)
    r, _ = decode_maps(t, 4, 96, refine=True)
    assert np.abs(r - kp.numpy()).max() < 0.35


def test_windowed_decoder_equals_full_bicubic_upsampling():
    torch.manual_seed(1)
    kp = torch.rand(4, 21, 2) * 120 + 4
    t, _ = make_targets(kp, torch.ones(4, 21), 16, 8, 1.0, background=False)
    t = t * (0.3 + 0.7 * torch.rand(4, 21, 1, 1))
    a, ca = decode_maps(t, 8, 128, refine=False)
    b, cb = decode_maps_full(t, 128)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(ca, cb, atol=1e-5)
    r, _ = decode_maps(t, 8, 128, refine=True)
    inner = ((kp > 12) & (kp < 116)).all(-1).numpy()
    err_r = np.abs(r - kp.numpy())[inner].mean()
    assert err_r < np.abs(a - kp.numpy())[inner].mean() and err_r < 0.5
    assert ((0 <= ca) & (ca <= 1)).all()


class _Oracle(nn.Module):
    """Outputs Gaussian maps at fixed crop positions, whatever the input."""

    def __init__(self, config, kp_crop):
        super().__init__()
        self.config = config
        self.kp = torch.as_tensor(kp_crop, dtype=torch.float32)
        self.dummy = nn.Parameter(torch.zeros(1))

    def forward(self, x):
        n = x.shape[0]
        s = self.config.map_stride
        t, _ = make_targets(self.kp[None].repeat(n, 1, 1), torch.ones(n, 21), self.config.map_size, s, 8.0 / s, True)
        return [t * 0.9]


def test_detect_maps_keypoints_back_to_the_image_for_right_and_left_hands():
    cfg = make_config("cpu", input_size=128)
    kp_crop = np.random.default_rng(2).uniform(30, 98, (21, 2))
    det = Detector(_Oracle(cfg, kp_crop))
    img = np.zeros((300, 400, 3), np.uint8)
    boxes = np.array([[150.0, 120.0, 90.0], [300.0, 200.0, 160.0]])
    kp, conf = det.detect([img, img], boxes, hands=["right", "left"])
    M = crop_matrices(boxes, 128, mirror=np.array([False, True]))
    expected = crop_to_image(np.stack([kp_crop, kp_crop]), M)
    np.testing.assert_allclose(kp, expected, atol=0.35 * 160 / 128)
    assert kp.shape == (2, 21, 2) and conf.shape == (2, 21)
    np.testing.assert_allclose(conf, 0.9, atol=0.05)
    assert expected[1, :, 0].mean() > 300 - 80  # the left hand's crop was mirrored


def test_detect_batches_and_threads(tmp_path):
    det = Detector.random("cpu", threads=1, input_size=64)
    det.batch_size = 3
    img = np.random.default_rng(0).integers(0, 255, (100, 120, 3), dtype=np.uint8)
    boxes = np.array([[60.0, 50.0, 80.0]] * 7)
    before = torch.get_num_threads()
    try:
        kp, conf = det.detect(img, boxes)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert kp.shape == (7, 21, 2) and conf.shape == (7, 21)
    np.testing.assert_allclose(conf, conf[[0]].repeat(7, 0), atol=1e-3)  # same crop in every batch
    kp0, conf0 = det.detect(img, np.zeros((0, 3)))
    assert kp0.shape == (0, 21, 2)


def test_detect_rejects_bad_input():
    det = Detector.random("cpu", input_size=32)
    img = np.zeros((50, 60, 3), np.uint8)
    with pytest.raises(ValueError, match="outside"):
        det.detect(img, [[500.0, 20.0, 30.0]])
    with pytest.raises(ValueError, match="uint8"):
        det.detect(img.astype(np.float32), [[30.0, 20.0, 30.0]])
    with pytest.raises(ValueError, match="images for"):
        det.detect([img, img], [[30.0, 20.0, 30.0]])
    with pytest.raises(ValueError, match="left"):
        det.detect(img, [[30.0, 20.0, 30.0]], hands=["up"])


def test_checkpoint_errors_name_the_file(tmp_path):
    torch.manual_seed(0)
    cpu = CPM(make_config("cpu", input_size=32))
    path = _ckpt(tmp_path / "cpu.pt", cpu)
    assert Detector.load(path).config == cpu.config
    with pytest.raises(ValueError, match="cpu.pt.*architecture 'cpu', not 'paper'"):
        Detector.load(path, arch="paper")
    five = _ckpt(tmp_path / "five.pt", CPM(make_config("cpu", input_size=32, num_keypoints=5)))
    with pytest.raises(ValueError, match="five.pt.*5 keypoints"):
        Detector.load(five)
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="corrupt.pt"):
        Detector.load(bad)
    # weights of another shape under a valid config
    other = CPM(make_config("cpu", input_size=32, stage_channels=64))
    mixed = tmp_path / "mixed.pt"
    save_checkpoint(mixed, {"config": cpu.config.to_dict(), "state_dict": other.state_dict()})
    with pytest.raises(ValueError, match="mixed.pt.*shape"):
        Detector.load(mixed)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        Detector.load(tmp_path / "missing.pt")
    torch.save({"weights": 1}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="foreign.pt: not an mvboot"):
        Detector.load(tmp_path / "foreign.pt")


def test_fp16_export_loads_and_matches(tmp_path):
    torch.manual_seed(0)
    model = CPM(make_config("cpu", input_size=64)).eval()
    src = _ckpt(tmp_path / "full.pt", model)
    export_checkpoint(src, tmp_path / "small.pt")
    assert (tmp_path / "small.pt").stat().st_size < 0.6 * src.stat().st_size
    a, b = Detector.load(src), Detector.load(tmp_path / "small.pt")
    crops = np.random.default_rng(0).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    with torch.inference_mode():  # the last stage's score maps, as detect reads them
        maps = [d.model(d.preprocess(crops))[-1].float().numpy() for d in (a, b)]
    np.testing.assert_allclose(maps[0], maps[1], atol=2e-2)


def test_vgg19_weights_from_a_local_file(tmp_path):
    torch.manual_seed(0)
    model = CPM(make_config("paper", input_size=32))
    sd = {f"features.{k}": torch.randn_like(v) for k, v in model.features.state_dict().items()}
    sd["features.28.weight"] = torch.zeros(512, 512, 3, 3)  # conv5_1 of a full VGG-19: ignored
    sd["classifier.0.weight"] = torch.zeros(4096, 25088)[:1]
    torch.save(sd, tmp_path / "vgg19.pth")
    assert model.load_vgg19(tmp_path / "vgg19.pth") == 24
    assert torch.equal(model.features[0].weight, sd["features.0.weight"])
    sd["features.0.weight"] = torch.zeros(64, 4, 3, 3)
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="bad.pth"):
        model.load_vgg19(tmp_path / "bad.pth")


def test_shipped_d0_loads_and_is_small():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "static" / "d0.pt"
    if not path.is_file():
        pytest.skip("static/d0.pt not built (bench/train_d0.sh)")
    assert path.stat().st_size <= 8 * 2**20
    det = Detector.load(path)
    assert det.config.arch == "cpu" and det.num_keypoints == 21
    img = np.zeros((200, 200, 3), np.uint8)
    kp, conf = det.detect(img, [[100.0, 100.0, 150.0]], "left")
    assert kp.shape == (1, 21, 2) and np.isfinite(kp).all()
