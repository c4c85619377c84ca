"""MediaPipe's hand networks converted to torch: equivalence with the reference runtime on real crops, checkpoints,
write-back, the in-process detector, fine-tuning, and the errors for bad files and failed fetches."""

import shutil
import struct

import numpy as np
import pytest
import torch

from core.crop import crop_images, crop_matrices, crop_to_image
from core.detector.graph_model import GraphModel, LiteRTRunner, TorchRunner, convert_tflite, export_tflite
from core.detector.landmark import SCALE, LandmarkDetector, upright_angles
from core.detector.palm import decode_palms, letterbox, weighted_nms
from core.detector.tflite_graph import read_graph


def reference(path):
    from ai_edge_litert.interpreter import Interpreter

    it = Interpreter(model_path=str(path), num_threads=2)
    it.allocate_tensors()
    names = {o["name"]: o["index"] for o in it.get_output_details()}

    def run(x):
        outs = []
        for i in range(len(x)):
            it.set_tensor(it.get_input_details()[0]["index"], x[i:i + 1])
            it.invoke()
            outs.append({n: it.get_tensor(k).copy() for n, k in names.items()})
        return {n: np.concatenate([o[n] for o in outs]) for n in names}

    return run


def landmark_crops(hand_views, rotate=True):
    """224-px landmark ROIs of the real views, upright from the true joints (as the detector's refine pass)."""
    images, boxes, kps, _, _ = hand_views
    b = boxes.copy()
    b[:, 2] *= SCALE
    M = crop_matrices(b, 224, angle_deg=upright_angles(kps) if rotate else None)
    return crop_images(images, M, 224), M


@pytest.mark.parametrize("name", ["mediapipe", "mediapipe-lite"])
def test_landmark_network_matches_the_reference_runtime_on_real_crops(mediapipe_models, hand_views, name):
    crops, _ = landmark_crops(hand_views)
    assert len(crops) >= 50
    x = crops.astype(np.float32) / 255.0
    ref = reference(mediapipe_models[f"{name}.tflite"])(x)
    gm = GraphModel.load(mediapipe_models[name])
    outs = TorchRunner(gm.net)(x)
    got = {gm.graph.names[t]: outs[k] for k, t in enumerate(gm.graph.outputs)}
    assert np.abs(got["Identity"] - ref["Identity"]).reshape(-1, 21, 3)[..., :2].max() <= 0.5  # px at 224
    assert np.abs(got["Identity_1"] - ref["Identity_1"]).max() <= 1e-3  # presence
    assert np.abs(got["Identity_2"] - ref["Identity_2"]).max() <= 1e-3  # handedness
    assert np.median(ref["Identity_1"]) > 0.5  # real hands: the comparison is not on empty crops


def test_palm_network_matches_the_reference_runtime_on_real_images(mediapipe_models, hand_views):
    images = hand_views[0][:50]
    x, _ = letterbox(images)
    ref = reference(mediapipe_models["mediapipe-palm.tflite"])(x)
    gm = GraphModel.load(mediapipe_models["mediapipe-palm"])
    outs = TorchRunner(gm.net)(x)
    raw_b, raw_s = outs[gm.graph.output_index("Identity")], outs[gm.graph.output_index("Identity_1")]
    sig = 1 / (1 + np.exp(-np.clip(raw_s, -100, 100)))
    sig_ref = 1 / (1 + np.exp(-np.clip(ref["Identity_1"], -100, 100)))
    assert np.abs(sig - sig_ref).max() <= 1e-3
    mine = decode_palms(raw_b, raw_s, 0.5)
    theirs = decode_palms(ref["Identity"], ref["Identity_1"], 0.5)
    n_found = 0
    for a, b in zip(mine, theirs, strict=True):
        a, b = weighted_nms(a), weighted_nms(b)
        assert len(a) == len(b)
        if len(a):
            n_found += 1
            assert np.abs(a.boxes - b.boxes).max() <= 0.5 and np.abs(a.keypoints - b.keypoints).max() <= 0.5
    assert n_found >= 25  # palms were found: the boxes were compared


def test_checkpoint_loads_without_the_tflite_file_and_trains(mediapipe_models, tmp_path):
    src = tmp_path / "lm.tflite"
    shutil.copy(mediapipe_models["mediapipe-lite.tflite"], src)
    ck = convert_tflite(src, tmp_path / "lm.pt", "hand_landmark", "mediapipe-lite")
    src.unlink()
    gm = GraphModel.load(ck)
    params = list(gm.net.parameters())
    assert params and all(p.requires_grad and p.dtype == torch.float32 for p in params)
    x = torch.rand(2, 224, 224, 3)
    before = gm.net(x)[0].detach()
    loss = gm.net(x)[0].square().mean()
    loss.backward()
    torch.optim.SGD(params, lr=1e-3).step()
    assert not torch.allclose(gm.net(x)[0], before)


def test_written_back_graph_matches_the_torch_network(mediapipe_models, hand_views, tmp_path):
    gm = GraphModel.load(mediapipe_models["mediapipe"])
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a "fine-tuned" network: every weight moved by up to 2 %
        for p in gm.net.parameters():
            p.mul_(1 + 0.02 * (torch.rand(p.shape, generator=g) - 0.5))
        for p in gm.net.params.values():  # rounded to what written_back stores (fp16): network and file agree
            p.copy_(p.half().float())
    data = gm.written_back()
    assert len(data) == len(gm.template) and data != gm.template
    crops, _ = landmark_crops(hand_views)
    x = crops[:20].astype(np.float32) / 255.0
    lite = LiteRTRunner(data, gm.graph)(x)
    torch_out = TorchRunner(gm.net)(x)
    assert np.abs(lite[0] - torch_out[0]).reshape(-1, 21, 3)[..., :2].max() <= 0.5
    assert np.abs(lite[1] - torch_out[1]).max() <= 1e-3
    # the same operators as the original file, in the same order
    assert [o.kind for o in read_graph(data).ops] == [o.kind for o in read_graph(gm.template).ops]


def test_detector_finds_real_hands_and_mirrors_left_ones(mediapipe_models, hand_views):
    images, boxes, kps, norm, _ = hand_views
    det = LandmarkDetector.load(mediapipe_models["mediapipe"])
    kp, conf = det.detect(images, boxes, "right")
    err = np.linalg.norm(kp - kps, axis=-1) / norm[:, None]
    assert (err < 0.2).mean() > 0.8 and np.all(conf == conf[:, :1])
    # the same hands mirrored and declared left: keypoints come back mirrored, as accurate
    flipped = [im[:, ::-1].copy() for im in images]
    fb = boxes.copy()
    fb[:, 0] = np.array([im.shape[1] for im in images]) - 1 - boxes[:, 0]
    kp2, _ = det.detect(flipped, fb, "left")
    kp2[..., 0] = np.array([im.shape[1] for im in images])[:, None] - 1 - kp2[..., 0]
    assert np.median(np.linalg.norm(kp2 - kp, axis=-1)) < 2.0


def test_detector_runtimes_agree(mediapipe_models, hand_views):
    images, boxes = hand_views[0][:12], hand_views[1][:12]
    a = LandmarkDetector.load(mediapipe_models["mediapipe"], runtime="litert").detect(images, boxes)
    b = LandmarkDetector.load(mediapipe_models["mediapipe"], runtime="torch").detect(images, boxes)
    assert np.abs(a[0] - b[0]).max() < 0.5 and np.abs(a[1] - b[1]).max() < 1e-3


def test_fine_tuning_lowers_the_error_and_exports_tflite(mediapipe_models, hand_views, tmp_path):
    from core.detector.loading import open_detector
    from core.training import Sample, train, train_config_for

    images, boxes, kps, norm, _ = hand_views
    samples = [Sample(images[i], kps[i], hand="right", norm=float(norm[i]), test_box=boxes[i])
               for i in range(len(images))]
    cfg = train_config_for("mediapipe", epochs=4, batch_size=8, lr=1e-4, val_fraction=0.0, threads=2,
                           warmup_steps=2, augment=None)
    out = tmp_path / "ft.pt"
    res = train(samples[:40], out, cfg, init=mediapipe_models["mediapipe"])
    assert res["epochs_done"] == 4 and res["config"]["arch"] == "mediapipe"
    det0 = open_detector(mediapipe_models["mediapipe"])
    det1 = open_detector(out)
    assert isinstance(det1, LandmarkDetector)

    def err(det):
        kp, _ = det.detect(images[:40], boxes[:40])
        return np.median(np.linalg.norm(kp - kps[:40], axis=-1))

    assert err(det1) < err(det0)  # it learned the training views
    tfl = export_tflite(out, tmp_path / "ft.tflite")
    ref = reference(tfl)
    crops, M = landmark_crops(hand_views)
    lm = ref(crops[:8].astype(np.float32) / 255.0)["Identity"].reshape(-1, 21, 3)[..., :2]
    ours = TorchRunner(GraphModel.load(out).net)(crops[:8].astype(np.float32) / 255.0)[0].reshape(-1, 21, 3)[..., :2]
    assert np.abs(crop_to_image(lm, M[:8]) - crop_to_image(ours, M[:8])).max() < 1.0  # fp16 storage


def test_a_diverging_fine_tune_stops_and_says_so(mediapipe_models, hand_views, tmp_path):
    from core.training import Sample, TrainingDiverged, train, train_config_for

    images, boxes, kps, norm, _ = hand_views
    samples = [Sample(images[i], kps[i] * (1e30 if i == 3 else 1), norm=float(norm[i]), test_box=boxes[i])
               for i in range(16)]  # one absurd label overflows the loss
    cfg = train_config_for("mediapipe", epochs=1, batch_size=4, warmup_steps=1, val_fraction=0.0, augment=None)
    with pytest.raises(TrainingDiverged, match="loss became (nan|inf).*stopped"):
        train(samples, tmp_path / "nan.pt", cfg, init=mediapipe_models["mediapipe"])
    assert not (tmp_path / "nan.pt").exists()  # no epoch finished: nothing written


# -- bad files ------------------------------------------------------------------------------------------------------
def _with_opcode(data: bytes, code: int) -> bytes:
    """The model with its first operator code changed to builtin `code` (both code fields)."""
    import tflite

    buf = bytearray(data)
    oc = tflite.Model.GetRootAsModel(buf, 0).OperatorCodes(0)
    tab = oc._tab
    struct.pack_into("<b", buf, tab.Pos + tab.Offset(4), min(code, 127))
    if tab.Offset(10):
        struct.pack_into("<i", buf, tab.Pos + tab.Offset(10), code)
    return bytes(buf)


def test_an_unknown_operator_is_named_with_the_file(mediapipe_models, tmp_path):
    data = mediapipe_models["mediapipe-lite.tflite"].read_bytes()
    bad = tmp_path / "odd.tflite"
    bad.write_bytes(_with_opcode(data, 28))  # TANH
    with pytest.raises(ValueError, match=r"odd\.tflite: operator TANH .*not supported"):
        convert_tflite(bad, tmp_path / "odd.pt", "hand_landmark", "mediapipe-lite")
    assert not (tmp_path / "odd.pt").exists()


def test_truncated_and_tampered_files_are_refused(mediapipe_models, tmp_path):
    data = mediapipe_models["mediapipe-lite.tflite"].read_bytes()
    cut = tmp_path / "cut.tflite"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match=r"cut\.tflite"):
        convert_tflite(cut, tmp_path / "cut.pt", "hand_landmark", "mediapipe-lite")
    with pytest.raises(ValueError, match=r"cut\.tflite: sha256 .* does not match"):
        convert_tflite(cut, tmp_path / "cut.pt", "hand_landmark", "mediapipe-lite", expected_sha256="0" * 64)
    with pytest.raises(ValueError, match="not a TFLite model"):
        read_graph(b"garbage!" * 10, "garbage.tflite")


def test_fetch_without_a_registry_fails_in_one_clear_line(tmp_path, monkeypatch):
    from app.models import FetchError, fetch_mediapipe

    monkeypatch.setenv("PIP_CONFIG_FILE", "/dev/null")
    monkeypatch.delenv("PIP_FIND_LINKS", raising=False)
    monkeypatch.delenv("PIP_EXTRA_INDEX_URL", raising=False)
    with pytest.raises(FetchError) as info:
        fetch_mediapipe(cache=tmp_path, pip_args=["--index-url", "http://127.0.0.1:9/simple", "--retries", "0",
                                                  "--timeout", "2", "--no-cache-dir"])
    msg = str(info.value)
    assert "\n" not in msg and "pip download mediapipe==0.10.21 failed" in msg
    assert "mvboot models fetch mediapipe" in msg
    assert not list((tmp_path / "mediapipe").glob("*.pt")) and not list((tmp_path / "mediapipe").glob("*.tflite"))


def test_a_tampered_cached_file_is_refused(mediapipe_models, tmp_path):
    from app.models import MEDIAPIPE, FetchError, fetch_mediapipe, tflite_path

    for name in MEDIAPIPE:
        dst = tflite_path(name, tmp_path)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(mediapipe_models[f"{name}.tflite"], dst)
    bad = tflite_path("mediapipe-lite", tmp_path)
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(FetchError, match=r"hand_landmark_lite\.tflite: sha256 does not match.*--force"):
        fetch_mediapipe(["mediapipe-lite"], cache=tmp_path)
    assert not (tmp_path / "mediapipe" / "mediapipe-lite.pt").exists()
    # an intact file in the same cache converts without any download
    assert fetch_mediapipe(["mediapipe"], cache=tmp_path)["mediapipe"].is_file()


def test_batched_runtimes_match_one_at_a_time(mediapipe_models, hand_views):
    """The palm graph's RESHAPEs are stored for batch 1: a batch must still give each image its own outputs."""
    for name, x in (("mediapipe-palm", letterbox(hand_views[0][:6])[0]),
                    ("mediapipe", landmark_crops(hand_views)[0][:6].astype(np.float32) / 255.0)):
        gm = GraphModel.load(mediapipe_models[name])
        batched = LiteRTRunner(gm.written_back(), gm.graph)(x)
        single = [LiteRTRunner(gm.written_back(), gm.graph)(x[i:i + 1]) for i in range(len(x))]
        for k in range(len(batched)):
            assert np.abs(batched[k] - np.concatenate([s[k] for s in single])).max() < 1e-3


def test_palm_boxes_rescue_hands_the_given_box_missed(mediapipe_models, hand_views):
    """Boxes 2.5 times too large and off the hand's centre (a lost track, a wrong body): the landmark network alone
    finds few hands; with the palm detector's box tried where confidence is low, most are found."""
    from core.detector.loading import open_palm_detector
    from core.detector.palm_boxes import with_palm_retry

    images, boxes, kps, norm, _ = hand_views
    images, kps, norm = images[:30], kps[:30], norm[:30]
    whole = boxes[:30].copy()
    whole[:, 2] *= 2.5
    whole[:, :2] += norm[:, None] * np.array([0.8, -0.6])
    det = LandmarkDetector.load(mediapipe_models["mediapipe"])

    def found(kp):
        return float((np.median(np.linalg.norm(kp - kps, axis=-1), axis=1) < 0.2 * norm).mean())

    plain = found(det.detect(images, whole)[0])
    rescued = found(with_palm_retry(det.detect, open_palm_detector(mediapipe_models["mediapipe-palm"]))(
        images, whole)[0])
    print(f"hands found: {plain:.2f} in the given boxes, {rescued:.2f} with palm boxes")
    assert rescued >= 0.8 and rescued > plain + 0.2


def test_detect_without_a_box_uses_the_palm_detector(mediapipe_models, hand_views, tmp_path, capsys):
    import json

    import cv2

    from app.cli import main

    images, _, kps, norm, _ = hand_views
    path = tmp_path / "view.jpg"
    cv2.imwrite(str(path), cv2.cvtColor(images[0], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert main(["detect", "--model", "mediapipe", str(path), "--out", str(tmp_path / "out")]) == 0
    res = json.loads((tmp_path / "out" / "view.json").read_text())
    err = np.linalg.norm(np.array(res["keypoints"]) - kps[0], axis=-1)
    assert np.median(err) < 0.2 * norm[0]
    h, w = images[0].shape[:2]
    centre = (kps[0].min(0) + kps[0].max(0)) / 2
    assert res["box"] != [(w - 1) / 2, (h - 1) / 2, min(w, h)]  # not the whole image: the palm's box
    assert np.linalg.norm(np.array(res["box"][:2]) - centre) < 0.5 * norm[0]


def test_a_crop_prior_detects_each_view_in_one_crop_as_well_as_the_search(mediapipe_models, hand_views):
    """With the angle that turns each hand upright (here from the truth, in a round from the neighbouring frame's 3D
    hand), a view costs one crop, as accurate as the rotation search and refine pass."""
    from core.crop_priors import upright_angle

    images, boxes, kps, norm, _ = hand_views
    det = LandmarkDetector.load(mediapipe_models["mediapipe"])
    kp_s, _ = det.detect(images, boxes, "right")
    assert det.counts.crops == 5 * len(images) and det.counts.with_prior == 0
    angles = upright_angle(kps[:, 9] - kps[:, 0])
    det.counts = type(det.counts)()
    kp_p, conf = det.detect(images, boxes, "right", angles=angles)
    c = det.counts
    assert c.views == c.with_prior == len(images) and c.crops == len(images) + c.refined + 5 * c.searched
    assert c.crops <= 1.1 * len(images)
    pck = [float((np.linalg.norm(k - kps, axis=-1) / norm[:, None] < 0.2).mean()) for k in (kp_s, kp_p)]
    assert pck[1] >= pck[0] - 0.01, pck
    # A prior pointing the wrong way: the crop's landmarks say the hand is turned, and one more crop turned by
    # them takes over (the refine pass); the network keeps its presence on a turned hand, so presence alone would not.
    for off in (180.0, 135.0):
        det.counts = type(det.counts)()
        kp_w, _ = det.detect(images, boxes, "right", angles=angles + off)
        assert det.counts.refined >= 0.8 * len(images), det.counts
        pck_w = float((np.linalg.norm(kp_w - kps, axis=-1) / norm[:, None] < 0.2).mean())
        assert pck_w >= pck[0] - 0.02, (off, pck_w, pck)
    with pytest.raises(ValueError, match="angles"):
        det.detect(images, boxes, "right", angles=angles[:3])
