"""Validation of d_{i+1} against d_i on held-out labels: the statistics (core.validation) and the round's guard
(app.loop.finish): a worse model is kept out and said so, a better one taken, held-out frames never trained on."""

import numpy as np
import pytest

from app.loop.detectors import resolve_model
from app.loop.finish import finish_round
from app.loop.review import auto_review
from app.loop.start import start_round
from core.params import BootstrapParams
from core.training import TrainConfig
from core.validation import HeldOut, compare, holdout, leave_one_view_out
from db.panoptic import import_panoptic
from db.singles import import_singles
from db.store import Store
from tests.conftest import ring_rig
from tests.test_pipeline import gt_detections, world  # noqa: F401 - the module's capture fixture


def _examples(rng, n_frames=30, views=8, shift_after=0.0, noise_after=0.08):
    N = n_frames * views
    ref = rng.uniform(0, 100, (N, 21, 2))
    before = ref + rng.normal(0, 0.08 * 40, ref.shape)
    after = ref + rng.normal(0, noise_after * 40, ref.shape) + shift_after * 40
    group = np.where(np.arange(N) % 2 == 0, "easy", "side")
    return HeldOut(before, after, ref, np.full(N, 40.0), group, np.repeat(np.arange(n_frames), views))


def test_compare_calls_worse_better_and_same_with_a_bootstrap_interval():
    rng = np.random.default_rng(0)
    worse = compare(_examples(rng, shift_after=0.12))
    assert worse["verdict"] == "worse" and worse["groups"]["side"]["interval_95"][1] < 0
    assert worse["metric"] == "pck@0.2"
    assert worse["groups"]["easy"]["before"]["pck@0.2"] > worse["groups"]["easy"]["after"]["pck@0.2"]
    better = compare(_examples(rng, noise_after=0.03))
    assert better["verdict"] == "better" and better["groups"]["all"]["interval_95"][0] > 0
    same = _examples(rng)
    same = HeldOut(same.before, same.before.copy(), same.reference, same.norm, same.group, same.cluster)
    s = compare(same)
    assert s["verdict"] == "same" and s["groups"]["all"]["difference"] == 0.0
    few = compare(_examples(rng, n_frames=2, shift_after=0.3))
    assert few["verdict"] == "too few" and few["groups"]["easy"]["verdict"] == "too few"
    five = compare(_examples(rng, n_frames=5, views=20, shift_after=0.3))  # 50 views a class, but 5 frames
    assert five["groups"]["easy"]["before"]["examples"] >= 20 and five["verdict"] == "too few"
    assert compare(HeldOut.concat([]))["verdict"] == "too few"


def test_a_systematic_offset_under_the_tolerance_is_called_worse():
    """d_{i+1} more precise but moved 0.07 hand lengths one way: PCK@0.2 calls it better, the offset check worse."""
    rng = np.random.default_rng(1)
    moved = compare(_examples(rng, shift_after=0.05, noise_after=0.04))
    assert moved["groups"]["side"]["verdict"] == "better" and moved["groups"]["easy"]["verdict"] == "better"
    off = moved["offset"]
    assert off["verdict"] == "worse" and off["interval_95"][0] > 0.05 and off["after"] > 0.06 > 0.02 > off["before"]
    assert moved["verdict"] == "worse"
    unmoved = compare(_examples(rng, noise_after=0.04))  # as precise, no offset: better
    assert unmoved["offset"]["verdict"] == "same" and unmoved["verdict"] == "better"
    t0 = _examples(rng, shift_after=0.05, noise_after=0.04)
    t0 = HeldOut(t0.before, t0.after, t0.reference, t0.norm, np.full(len(t0.norm), "t0"), t0.cluster)
    assert compare(t0)["offset"]["verdict"] == "too few"  # T0 images are not views: not in the offset


def test_holdout_takes_whole_keys_and_leaves_enough_to_train():
    keys = np.repeat(np.arange(20), 5)
    h = holdout(keys, 0.15, seed=1, min_keep=3)
    assert len(np.unique(keys[h])) == 3 and not (set(keys[h]) & set(keys[~h]))
    assert len(np.unique(keys[holdout(keys, 0.15, seed=1, min_keep=3, min_held=6)])) == 6
    assert holdout(np.arange(8), 0.15, seed=1, min_keep=3, min_held=6).sum() == 5  # 3 stay to train on
    assert not holdout(np.arange(8), 0.0, seed=1, min_held=6).any()  # a share of 0 holds nothing out
    assert (h == holdout(keys, 0.15, seed=1, min_keep=3)).all()
    assert not holdout(np.arange(3), 0.15, seed=1).any()  # nothing to hold out
    assert not holdout(np.arange(4), 0.5, seed=1, min_keep=3).any()  # would leave too few to train on


def test_each_views_reference_comes_from_the_other_views():
    rig = ring_rig(8, distortion=(0, 0, 0, 0, 0))
    rng = np.random.default_rng(4)
    X = rng.normal(0, 0.05, (2, 21, 3))
    kp = rig.project(X)  # (2, V, 21, 2)
    bad = kp.copy()
    bad[0, 3] += 30.0  # view 3 of frame 0 detected 30 px off
    conf = np.ones(kp.shape[:3])
    ref = leave_one_view_out(bad, conf, rig, BootstrapParams())
    assert np.abs(ref - kp).max() < 1e-3  # the truth in every view, the wrong one included
    conf[1] = 0.0  # nothing confident: no reference
    assert np.isnan(leave_one_view_out(bad, conf, rig, BootstrapParams())[1]).all()


def shifted_detections(d0_id, shift):
    """Stands in for detecting with a trained d_{i+1} on the held-out frames: the ground truth shifted by `shift`
    px, stored as that model's detections (0: a detector better than d0's noisy ones)."""

    def detect(store, model, cid, params, hand="right", rows=None, progress=None, **kw):
        if model.id == d0_id:
            return 0
        gt = store.get_gt_hands2d(cid)
        grid = store.image_grid(cid)
        pts = gt["points"][rows, :, 0].astype(np.float64) + shift
        store.bulk_add_detections(model.id, grid.image_ids[rows].ravel(), np.nan_to_num(pts).reshape(-1, 21, 2),
                                  np.full((pts.shape[0] * pts.shape[1], 21), 0.9))
        return pts.shape[0] * pts.shape[1]

    return detect


@pytest.mark.parametrize("shift, taken", [(25.0, False), (0.0, True), (3.0, False)])
def test_a_worse_round_keeps_d_i_and_a_better_one_is_taken(world, tmp_path, monkeypatch, capsys, shift,  # noqa: F811
                                                          taken):
    root, cap, singles, d0 = world
    with Store(tmp_path / "v.db") as store:
        cid = import_panoptic(store, cap).capture_id
        import_singles(store, singles)
        model = resolve_model(store, str(d0))
        gt_detections(store, cid, model.id, np.random.default_rng(0), noise=2.0, wrong=0.05)
        rnd = start_round(store, model=str(d0), params={"window": 1, "n_best": 12})
        auto_review(store)
        import app.loop.validate as validate_mod

        monkeypatch.setattr(validate_mod, "detect_capture", shifted_detections(model.id, shift))
        trained_on: list[int] = []
        import app.loop.finish as finish_mod

        real_train = finish_mod.train

        def spy(samples, *a, **k):
            trained_on.extend(int(s.meta["label_id"]) for s in samples)
            return real_train(samples, *a, **k)

        monkeypatch.setattr(finish_mod, "train", spy)
        r = finish_round(store, rnd.index, config=TrainConfig(epochs=1, batch_size=8, augment=None),
                         holdout_share=0.5)
        v = r.metrics["validation"]
        assert v["held_out"]["frames"] >= 4 and v["groups"]["all"]["before"]["examples"] >= 20
        # no label of a held-out frame (any of its views) was trained on
        labels = store.training_labels(rounds=[rnd.index], manual=False)
        tris = store.get_triangulations(rnd.index)
        held_frames = {int(t) for t, lid in zip(labels.triangulation_ids, labels.label_ids, strict=True)
                       if lid not in trained_on}
        assert len(held_frames) == v["held_out"]["frames"]
        assert not {int(t) for t, lid in zip(labels.triangulation_ids, labels.label_ids, strict=True)
                    if lid in trained_on} & held_frames
        assert len(tris.ids) > 0
        d1_id = store.get_model(v["model"]).id
        assert store.get_model(d1_id).metrics["validation"]["verdict"] == v["verdict"]
        if taken:
            assert v["verdict"] == "better" and not v["rejected"] and r.model_out_id == d1_id
            assert resolve_model(store, None).id == d1_id
        else:
            assert v["verdict"] == "worse" and v["rejected"] and r.model_out_id == model.id
            if shift < 10:  # more precise than d_i's detections, 3 px off one way: only the offset check sees it
                assert all(g["verdict"] != "worse" for k, g in v["groups"].items() if k != "all")
                assert v["offset"]["verdict"] == "worse" and v["offset"]["interval_95"][0] > 0.01
            assert r.metrics["rejected_model_id"] == d1_id
            assert resolve_model(store, None).id == model.id  # the next round starts from d_i
            r2 = finish_round(store, rnd.index)  # a finished round stays as it is
            assert r2.model_out_id == model.id


def test_round_finish_says_so_in_one_line_and_accept_worse_takes_it(world, tmp_path, monkeypatch,  # noqa: F811
                                                                   capsys):
    from app.cli import main

    root, cap, singles, d0 = world
    db = str(tmp_path / "w.db")
    with Store(db) as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        gt_detections(store, cid, model.id, np.random.default_rng(0), noise=2.0, wrong=0.05)
        start_round(store, model=str(d0), params={"window": 1, "n_best": 12})
        auto_review(store)
    import app.loop.validate as validate_mod

    monkeypatch.setattr(validate_mod, "detect_capture", shifted_detections(model.id, 25.0))
    import app.loop.finish as finish_mod

    monkeypatch.setattr(finish_mod, "default_train_config",
                        lambda epochs=4, arch=None, **kw: TrainConfig(epochs=1, batch_size=8, augment=None))
    # a 12-frame capture: hold out half its accepted frames, to have enough views to judge
    assert main(["round", "finish", "--db", db, "--epochs", "1", "--no-progress", "--accept-worse",
                 "--holdout-share", "0.5"]) == 0
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if "validation worse" in ln]
    assert len(line) == 1 and ("side" in line[0] or "easy" in line[0]), err
    with Store(db) as store:
        r = store.get_round(0)
        assert r.metrics["validation"]["verdict"] == "worse" and not r.metrics["validation"]["rejected"]
        assert r.model_out_id != model.id


def test_t0_labelled_in_every_view_of_a_frame_is_held_out_whole(world, tmp_path):  # noqa: F811
    """T0 labels on the views of multiview frames (Annotate's "Label every view of the frame"): a held-out frame
    leaves training with all its views, so no view of a training frame is scored against; singles stay per image."""
    from app.loop.validate import held_out_labels

    root, cap, singles, d0 = world
    with Store(tmp_path / "t0.db") as store:
        cid = import_panoptic(store, cap).capture_id
        import_singles(store, singles)
        ids = store.image_grid(cid).image_ids  # (F, V)
        kp = np.nan_to_num(store.get_gt_hands2d(cid)["points"][:, :, 0]).reshape(-1, 21, 2)
        store.add_labels(ids.ravel(), kp, np.ones((ids.size, 21)), source="manual")
        labels = store.training_labels(manual=True)
    frame_of = {int(i): f for (f, _), i in np.ndenumerate(ids)}
    on_frames = np.array([int(i) in frame_of for i in labels.image_ids])
    assert on_frames.sum() == ids.size and (~on_frames).sum() > 20
    frames_held = 0
    for seed in range(8):
        held = held_out_labels(labels, seed)
        by_frame: dict[int, set] = {}
        for i, h in zip(labels.image_ids[on_frames], held[on_frames], strict=True):
            by_frame.setdefault(frame_of[int(i)], set()).add(bool(h))
        assert all(len(s) == 1 for s in by_frame.values()), by_frame  # a frame is held out whole or not at all
        assert any(s == {False} for s in by_frame.values())
        frames_held += sum(s == {True} for s in by_frame.values())
        assert 0 < held[~on_frames].sum() < (~on_frames).sum()  # singles: a share of the images
    assert frames_held > 0  # frames are drawn beside the singles, one key each
