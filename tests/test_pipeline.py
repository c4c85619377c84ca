"""The bootstrapping round end to end on a small synthetic capture, with detections derived from ground truth
(so the test checks the pipeline, not a detector) and a tiny detector trained for real in `finish_round`."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from app.loop import detect as loop_detect
from app.loop.common import PipelineError
from app.loop.detect import detect_capture
from app.loop.detectors import load_detector, resolve_model
from app.loop.finish import build_labels, finish_round
from app.loop.review import auto_review, simulated_review
from app.loop.shadow import shadow_report
from app.loop.start import start_round
from core.params import BootstrapParams
from core.synth.capture import write_capture, write_singles
from core.training import TrainConfig, load_singles, train
from db.panoptic import import_panoptic
from db.singles import import_singles
from db.store import Store


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    cap = write_capture(root / "cap", rig="dome10", frames=12, seed=3, width=240, height=180)
    singles = write_singles(root / "singles", count=24, seed=4, size=96)
    d0 = root / "d0.pt"
    train(load_singles(singles), d0, TrainConfig(epochs=1, batch_size=8, augment=None, model={"input_size": 64}))
    return root, cap, singles, d0


def gt_detections(store, cid, model_id, rng, noise=0.8, wrong=0.1):
    """Detections = ground truth + noise, with a share replaced by wrong pixels, stored for `model_id`."""
    gt = store.get_gt_hands2d(cid)
    grid = store.image_grid(cid)
    pts = gt["points"][:, :, 0].astype(np.float64)
    F, V = pts.shape[:2]
    kp = pts + rng.normal(0, noise, pts.shape)
    bad = rng.random((F, V, 21)) < wrong
    kp[bad] += rng.uniform(25, 60, (bad.sum(), 2))
    conf = np.where(gt["in_image"][:, :, 0], 0.9, 0.05)
    kp = np.where(np.isfinite(kp), kp, 0.0)
    store.bulk_add_detections(model_id, grid.image_ids.ravel(), kp.reshape(-1, 21, 2), conf.reshape(-1, 21))
    return gt


def test_round_queue_review_labels_and_training(world, tmp_path):
    root, cap, singles, d0 = world
    with Store(tmp_path / "m.db") as store:
        cid = import_panoptic(store, cap).capture_id
        import_singles(store, singles)
        model = resolve_model(store, str(d0))
        gt = gt_detections(store, cid, model.id, np.random.default_rng(0))
        rnd = start_round(store, model=str(d0), params={"window": 2, "n_best": 5})
        assert rnd.status == "review" and rnd.index == 0
        cands = store.candidates(rnd.index)
        assert 1 <= len(cands) <= 5
        assert len({c.frame_number // 2 for c in cands}) == len(cands)  # at most one frame per window
        # rerunning is idempotent: same queue
        start_round(store, params={"window": 2, "n_best": 5})
        assert [c.id for c in store.candidates(rnd.index)] == [c.id for c in cands]
        out = auto_review(store)
        assert out["accepted"] == len(cands)
        n = build_labels(store)
        assert n > 0 and build_labels(store) == n  # idempotent
        labels = store.training_labels(rounds=[0], manual=False)
        grid = store.image_grid(cid)
        pos = {int(i): (f, v) for (f, v), i in np.ndenumerate(grid.image_ids)}
        errs = []
        for i, img in enumerate(labels.image_ids):
            f, v = pos[int(img)]
            m = labels.weight[i] > 0
            errs.append(np.linalg.norm(labels.keypoints[i][m] - gt["points"][f, v, 0][m], axis=-1))
        errs = np.concatenate(errs)
        assert np.median(errs) < 1.5 and np.mean(errs > 4.0) < 0.01  # labels agree with the truth
        report = shadow_report(store, 0)
        assert report["labels"] == len(labels.label_ids) and report["false_triangulation_rate"] < 0.01
        assert report["queued_frames"] == len(cands) and report["queue_false_triangulation_rate"] < 0.01
        # the accepted 3D hands against the renderer's, in mm: detections 0.8 px off give a few mm
        assert report["accepted_3d_joints"] > 0 and 0 < report["accepted_3d_median_mm"] < 5
        assert report["accepted_3d_median_mm"] <= report["accepted_3d_p90_mm"] < 20
        steps = []
        rnd = finish_round(store, config=TrainConfig(epochs=1, batch_size=8, augment=None),
                                    out_dir=tmp_path, progress=lambda s, d, t: steps.append((s, d, t)),
                                    max_samples=40)
        assert rnd.status == "finished" and rnd.model_out_id is not None
        assert steps and steps[-1][1] == steps[-1][2]
        d1 = store.get_model(rnd.model_out_id)
        assert d1.parent_id == model.id and Path(d1.path).parent == tmp_path and Path(d1.path).is_file()
        assert resolve_model(store, None).id == d1.id  # the next round starts from d1


def test_label_support_gate_drops_weakly_supported_joints(world, tmp_path):
    """`min_label_inliers` gives weight 0 to the joints of accepted frames that fewer inlier views support."""
    root, cap, singles, d0 = world
    with Store(tmp_path / "g.db") as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        gt_detections(store, cid, model.id, np.random.default_rng(1), wrong=0.35)
        rnd = start_round(store, model=str(d0), params={"window": 2, "n_best": 5, "min_avg_inliers": 3,
                                                                 "min_label_inliers": 6})
        auto_review(store)
        assert build_labels(store) > 0
        labels = store.training_labels(rounds=[0], manual=False)
        tris = store.get_triangulations(rnd.index, ids=sorted({int(t) for t in labels.triangulation_ids}))
        support = tris.tri.n_inliers  # (N, 21) inlier views per joint
        row = {int(t): i for i, t in enumerate(tris.ids)}
        s = support[[row[int(t)] for t in labels.triangulation_ids]]
        assert (labels.weight[s < 6] == 0).all()
        assert (s < 6).any() and (labels.weight[s >= 6] > 0).any()  # the gate bites, and keeps the rest


def test_simulated_review_accepts_right_hands_and_rejects_wrong_fingers(world, tmp_path, capsys):
    root, cap, singles, d0 = world
    with Store(tmp_path / "s.db") as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        gt_detections(store, cid, model.id, np.random.default_rng(2))
        rnd = start_round(store, model=str(d0), params={"window": 2, "n_best": 5})
        tris = store.get_triangulations(rnd.index)
        n = len(store.candidates(rnd.index))
        out = simulated_review(store, max_finger_px=6.0)
        assert out == {"accepted": n, "rejected": 0, "fingers_rejected": 0}  # labels from the truth look right
        assert {v.reviewer for v in store.standing_verdicts(rnd.index)} == {"simulated"}
        assert simulated_review(store) == {"accepted": 0, "rejected": 0, "fingers_rejected": 0}
        assert len(tris) >= n
    # a reviewer stricter than the detections' noise rejects fingers or frames, and says why
    with Store(tmp_path / "s2.db") as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        gt_detections(store, cid, model.id, np.random.default_rng(3), noise=2.0)
        rnd = start_round(store, model=str(d0), params={"window": 2, "n_best": 5, "sigma": 8.0})
        from app.cli import main

        assert main(["review", "--simulated", "0.5", "--db", str(tmp_path / "s2.db")]) == 0  # the CLI's way in
        out = json.loads(capsys.readouterr().out)
        assert out["rejected"] + out["fingers_rejected"] > 0
        vs = store.standing_verdicts(rnd.index)
        assert all("simulated reviewer" in v.reason for v in vs if v.decision == "reject")
        assert all("simulated reviewer" in why for v in vs for why in v.rejected_fingers.values())


def test_cli_bootstrap_runs_headless_rounds_with_the_simulated_reviewer(world, tmp_path, capsys):
    from app.cli import main

    root, cap, singles, d0 = world
    db = str(tmp_path / "b.db")
    assert main(["import", "panoptic", str(cap), "--db", db]) == 0
    assert main(["import", "singles", str(singles), "--db", db]) == 0
    with Store(db) as store:  # d0's detections, derived from the truth, stored before the round (it reuses them)
        gt_detections(store, 1, resolve_model(store, str(d0)).id, np.random.default_rng(4))
    capsys.readouterr()
    assert main(["bootstrap", "--db", db, "--rounds", "1", "--simulated", "8", "--model", str(d0), "--epochs", "1",
                 "--window", "2", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["round"] == 0 and out["status"] == "finished" and out["model_out"] is not None
    with Store(db) as store:
        rnd = store.get_round(0)
        verdicts = store.standing_verdicts(rnd.index)
        assert len(verdicts) == len(store.candidates(rnd.index)) > 0  # every queued frame got a verdict
        assert {v.reviewer for v in verdicts} == {"simulated"}
        assert any(v.decision == "accept" for v in verdicts) and out["counts"]["labels"] > 0
    assert main(["bootstrap", "--db", db, "--auto", "--simulated", "8"]) == 1
    assert "not both" in capsys.readouterr().err


def test_cli_round_end_to_end_on_each_backend(world, db_url, tmp_path, capsys, monkeypatch):
    """init, import, round start, review --auto, round finish and status through the CLI, on SQLite and on a
    PostgreSQL server (`--db postgresql+psycopg://...`)."""
    from app.cli import main

    root, cap, singles, d0 = world
    monkeypatch.chdir(tmp_path)  # wherever a command puts its files by default stays in this test's folder
    db = ["--db", db_url]
    assert main(["init", *db, "--models-dir", "models"]) == 0  # a server store needs the setting; SQLite takes it
    assert main(["import", "panoptic", str(cap), *db]) == 0
    assert main(["import", "singles", str(singles), *db]) == 0
    with Store(db_url) as store:  # d0's detections from the truth, stored before the round (it reuses them)
        gt_detections(store, 1, resolve_model(store, str(d0)).id, np.random.default_rng(5))
    capsys.readouterr()
    assert main(["round", "start", *db, "--model", str(d0), "--window", "2", "--n-best", "5", "--no-progress"]) == 0
    started = json.loads(capsys.readouterr().out)
    assert started["status"] == "review" and started["counts"]["candidates"] > 0
    assert main(["review", "--auto", *db]) == 0
    reviewed = json.loads(capsys.readouterr().out)
    assert reviewed["accepted"] > 0
    assert main(["round", "finish", *db, "--epochs", "1", "--no-progress"]) == 0
    finished = json.loads(capsys.readouterr().out)
    assert finished["status"] == "finished" and finished["model_out"] is not None
    assert main(["status", "--json", *db]) == 0
    st = json.loads(capsys.readouterr().out)
    rnd = st["rounds"][0]
    assert rnd["status"] == "finished" and rnd["by_decision"].get("accept") == reviewed["accepted"]
    assert rnd["candidates"] == started["counts"]["candidates"] == sum(rnd["by_decision"].values())
    assert rnd["labels"] > 0 and st["captures"][0]["images"] == 12 * 10
    assert main(["status", *db]) == 0  # the table form too
    assert "finished" in capsys.readouterr().out
    with Store(db_url) as store:
        d1 = store.get_model(finished["model_out"])
        assert d1.parent_id == started["model_in"] and Path(d1.path).is_file()
        assert Path(d1.path).parent == tmp_path / "models"


def test_errors_are_clear(tmp_path, mediapipe_models):
    with Store(tmp_path / "e.db") as store:
        with pytest.raises(PipelineError, match="no multiview capture"):
            start_round(store)
        d0 = resolve_model(store, None)  # nothing registered: MediaPipe's network is the default d0
        assert d0.architecture == "mediapipe" and d0.path == str(mediapipe_models["mediapipe"])
        with pytest.raises(PipelineError, match="neither a registered model"):
            resolve_model(store, str(tmp_path / "nope.pt"))
        with pytest.raises(PipelineError, match="no round"):
            auto_review(store)


class FlakyDetector:
    """Answers with fixed keypoints; raises on call number `fail_at` (a kill in the middle of detection)."""

    def __init__(self, fail_at=None):
        self.calls = 0
        self.fail_at = fail_at

    def detect(self, images, boxes, hands):
        self.calls += 1
        if self.calls == self.fail_at:
            raise KeyboardInterrupt("killed")
        n = len(images)
        kp = np.repeat(boxes[:, None, :2], 21, axis=1)
        return kp, np.full((n, 21), 0.5)


def test_detection_resumes_after_a_kill_and_skips_corrupt_images(world, tmp_path, monkeypatch):
    root, cap, _, d0 = world
    with Store(tmp_path / "k.db") as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        grid = store.image_grid(cid)
        broken = grid.paths[5][2]
        (tmp_path / "keep.jpg").write_bytes(open(broken, "rb").read())
        try:
            open(broken, "wb").write(b"\xff\xd8 not really a jpeg")  # corrupt after import
            flaky = FlakyDetector(fail_at=3)
            monkeypatch.setattr(loop_detect, "load_detector", lambda m, threads=None: flaky)
            params = BootstrapParams()
            with pytest.raises(KeyboardInterrupt):
                detect_capture(store, model, cid, params)
            partial = store.detected_image_ids(model.id, cid)
            assert 0 < len(partial) < grid.image_ids.size
            again = FlakyDetector()
            monkeypatch.setattr(loop_detect, "load_detector", lambda m, threads=None: again)
            n = detect_capture(store, model, cid, params)
            done = store.detected_image_ids(model.id, cid)
            assert len(done) == grid.image_ids.size - 1 and n == len(done) - len(partial)
            assert int(grid.image_ids[5, 2]) not in done
            assert store.image_grid(cid).status[5][2] == "corrupt"
            assert detect_capture(store, model, cid, params) == 0  # nothing left to do
        finally:
            open(broken, "wb").write((tmp_path / "keep.jpg").read_bytes())


def test_cli_round_commands_report_clear_errors(tmp_path, capsys):
    from app.cli import main

    db = str(tmp_path / "c.db")
    assert main(["init", "--db", db]) == 0
    assert main(["review", "--auto", "--db", db]) == 1
    assert "no round yet" in capsys.readouterr().err
    assert main(["review", "--auto", "--simulated", "6", "--db", db]) == 1
    assert "not both" in capsys.readouterr().err
    assert main(["round", "start", "--db", db, "--model", str(tmp_path / "none.pt")]) == 1
    assert "neither a registered model nor a checkpoint" in capsys.readouterr().err
    assert main(["bootstrap", "--db", db]) == 1  # without --auto it needs a person
    assert "--auto" in capsys.readouterr().err


def test_a_mediapipe_round_detects_fine_tunes_and_survives_a_diverged_fine_tune(world, tmp_path, mediapipe_models,
                                                                              monkeypatch):
    """MediaPipe's network as d0 in process: real detections on every view, a queue, and d1 fine-tuned from d0's
    converted weights (a graph checkpoint). A fine-tune whose loss diverges leaves the round in review, says so,
    and keeps d0 the model in use."""
    from core.detector.landmark import LandmarkDetector
    from core.training import train_config_for

    root, cap, singles, _ = world
    with Store(tmp_path / "mp.db") as store:
        cid = import_panoptic(store, cap).capture_id
        import_singles(store, singles)
        det0 = load_detector(resolve_model(store, None))  # the default d0, counted from here
        det0.counts = type(det0.counts)()
        rnd = start_round(store, params={"window": 2, "n_best": 4, "sigma": 6.0})
        d0 = store.get_model(int(rnd.model_in_id))
        assert d0.architecture == "mediapipe" and isinstance(load_detector(d0), LandmarkDetector)
        assert rnd.counts["triangulated"] > 0
        # Crop priors: most views cost one crop (the body's forearm, then the previous frame's 3D hand)
        counts = load_detector(d0).counts
        assert counts.with_prior >= 0.8 * counts.views and counts.crops <= 1.6 * counts.views, counts
        auto_review(store)
        import torch

        from core.training.tasks import LandmarkTask

        cfg = train_config_for("mediapipe", epochs=1, batch_size=4, augment=None, val_fraction=0.0)
        with monkeypatch.context() as m:  # a fine-tune that diverges (the trigger itself: tests/test_mediapipe.py)
            m.setattr(LandmarkTask, "loss", lambda *a, **k: (torch.tensor(float("nan")), [0.0, 0.0]))
            with pytest.raises(ValueError, match="loss became nan"):
                finish_round(store, rnd.index, config=cfg, max_samples=12, out_dir=tmp_path)
        r = store.get_round(rnd.index)
        assert r.status == "review" and "loss became" in r.metrics["train_error"] and r.model_out_id is None
        assert resolve_model(store, None).id == d0.id  # d0 is still the model in use
        written: list[tuple[int, int]] = []  # (model id, image id) of every detection stored from here on
        real_add = Store.bulk_add_detections

        def spy(self, model_id, image_ids, *a, **k):
            written.extend((int(model_id), int(i)) for i in np.asarray(image_ids).ravel())
            return real_add(self, model_id, image_ids, *a, **k)

        monkeypatch.setattr(Store, "bulk_add_detections", spy)
        r = finish_round(store, rnd.index, config=cfg, max_samples=12, out_dir=tmp_path, eval_capture_ids=[cid],
                         eval_views=25)
        d1 = store.get_model(int(r.model_out_id))
        assert r.status == "finished" and d1.architecture == "mediapipe" and d1.parent_id == d0.id
        # Validation and before/after from the detections a round makes: d0's were stored by round start (none
        # made again), d1's made on whole frames (the held-out frames, and at least 25 views of ground truth) and
        # stored, which the next round start does not repeat.
        grid = store.image_grid(cid)
        assert {m for m, _ in written} == {d1.id}
        evaluated = {i for _, i in written}
        frames = np.isin(grid.image_ids, list(evaluated)).any(axis=1)
        assert len(evaluated) == grid.ok[frames].sum()
        n_eval = int(re.match(r"(\d+) views", r.metrics["pck_measured_on"]).group(1))
        assert 25 <= n_eval <= len(evaluated) and r.metrics["eval_seconds"] >= 0
        for key in ("pck_before", "pck_after"):
            assert 0 < r.metrics[key]["all"]["examples"] <= n_eval
        assert r.metrics["validation"]["verdict"] in ("better", "worse", "same", "too few")
        written.clear()
        start_round(store, params={"window": 2, "n_best": 4, "sigma": 6.0})
        again = [i for m, i in written if m == d1.id]
        assert len(again) == len(set(again)) and not set(again) & evaluated
        assert len(again) + len(evaluated) == grid.ok.sum()
        det = load_detector(d1)
        assert isinstance(det, LandmarkDetector)
        assert any((a != b).any() for a, b in zip(det.model.net.parameters(),
                                                   load_detector(d0).model.net.parameters(), strict=True))
        # d1 is the default blend of the fine-tuned weights with d0's; the fine-tuned checkpoint is kept beside it
        from core.detector.blend import effective_weights
        from core.detector.checkpoint import load_raw

        blend = d1.training_set["blend"]
        assert blend["alpha"] == 0.5 and blend["with"] == d0.name
        w0, w1, wt = (effective_weights(load_raw(p), p) for p in (d0.path, d1.path, blend["tuned"]))
        moved = [k for k in w1 if w1[k].is_floating_point() and not torch.equal(w0[k].float(), wt[k].float())]
        assert moved and all(torch.allclose(w1[k], (w0[k].float() + wt[k].float()) / 2, atol=1e-6) for k in moved)


def _auto_review_in_process(db: str) -> None:
    with Store(db) as store:
        auto_review(store)


def _queued_store(world, db, seed):
    root, cap, singles, d0 = world
    store = Store(db)
    cid = import_panoptic(store, cap).capture_id
    model = resolve_model(store, str(d0))
    gt_detections(store, cid, model.id, np.random.default_rng(seed))
    rnd = start_round(store, model=str(d0), params={"window": 1, "n_best": 8})
    return store, rnd


def test_auto_review_never_overrides_a_persons_verdict(world, tmp_path):
    """`review --auto` re-checks each candidate inside its write transaction: a person's verdict given after the
    auto run read the queue stands."""
    store, rnd = _queued_store(world, tmp_path / "a.db", 1)
    with store:
        open_ids = [c.id for c in store.candidates(rnd.index) if c.decision is None]
        assert len(open_ids) >= 4
        store.add_verdict(open_ids[0], "person", "reject", reason="thumb wrong")  # after the queue was read
        written = store.add_verdicts(open_ids, "auto", ["accept"] * len(open_ids), only_open=True)
        assert len(written) == len(open_ids) - 1
        standing = {v.candidate_id: (v.reviewer, v.decision) for v in store.standing_verdicts(rnd.index)}
        assert standing[open_ids[0]] == ("person", "reject")
        assert auto_review(store) == {"accepted": 0, "rejected": 0, "skipped": 0}  # nothing open is left


def test_concurrent_auto_reviews_leave_one_verdict_per_candidate(world, db_url):
    import multiprocessing as mp

    from sqlalchemy import func, select

    from db.models import Verdict

    store, rnd = _queued_store(world, db_url, 2)
    n = len(store.candidates(rnd.index))
    store.close()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_auto_review_in_process, args=(db_url,)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    with Store(db_url) as store, store.session() as s:
        counts = dict(s.execute(select(Verdict.candidate_id, func.count()).group_by(Verdict.candidate_id)).all())
    assert len(counts) == n and set(counts.values()) == {1}  # no run wrote over the other


def test_a_verdict_changed_after_labels_were_built_retires_its_labels(world, tmp_path):
    store, rnd = _queued_store(world, tmp_path / "c.db", 3)
    with store:
        auto_review(store)
        n = build_labels(store, rnd.index)
        accepted = store.standing_verdicts(rnd.index, decisions=["accept"])
        assert n > 0 and len(accepted) >= 2
        before = len(store.training_labels(rounds=[rnd.index], manual=False).label_ids)
        changed = accepted[0]
        store.add_verdict(changed.candidate_id, "person", "reject", reason="two fingers on one")
        assert build_labels(store, rnd.index) < n  # the rejected frame is no longer labelled
        live = store.training_labels(rounds=[rnd.index], manual=False)
        assert len(live.label_ids) < before
        with store.session() as s:  # kept, flagged, with the reason; nothing deleted
            from sqlalchemy import select

            from db.models import Label

            rows = s.execute(select(Label.superseded, Label.superseded_reason)
                             .where(Label.verdict_id == changed.verdict_id)).all()
        assert rows and all(sup and f"verdict {changed.verdict_id} no longer stands" in why for sup, why in rows)
        assert build_labels(store, rnd.index) == build_labels(store, rnd.index)  # idempotent


def test_checkpoints_live_in_the_stores_models_folder_wherever_commands_run(world, db_url, tmp_path, capsys,
                                                                           monkeypatch):
    """`init --models-dir` records the folder in the store; `round finish` run from another folder writes there,
    and a third folder finds the model (by the store, and by its file name inside the models folder)."""
    from app.cli import main
    from app.loop.models_home import stored_models_dir

    root, cap, singles, d0 = world
    first, second, third = (tmp_path / n for n in ("first", "second", "third"))
    for d in (first, second, third):
        d.mkdir()
    db = ["--db", db_url]
    monkeypatch.chdir(first)
    assert main(["init", *db, "--models-dir", "shared/models"]) == 0
    assert main(["import", "panoptic", str(cap), *db]) == 0
    assert main(["import", "singles", str(singles), *db]) == 0
    with Store(db_url) as store:
        gt_detections(store, 1, resolve_model(store, str(d0)).id, np.random.default_rng(6))
    assert main(["round", "start", *db, "--model", str(d0), "--window", "2", "--n-best", "5", "--no-progress"]) == 0
    assert main(["review", "--auto", *db]) == 0
    monkeypatch.chdir(second)
    capsys.readouterr()
    assert main(["round", "finish", *db, "--epochs", "1", "--no-progress"]) == 0
    finished = json.loads(capsys.readouterr().out)
    home = first / "shared" / "models"
    assert not (second / "models").exists() and not list(second.iterdir())
    monkeypatch.chdir(third)
    with Store(db_url) as store:
        assert stored_models_dir(store) == home
        d1 = resolve_model(store, None)  # the next round's model
        assert d1.id == finished["model_out"] and Path(d1.path).parent == home
        assert load_detector(d1).num_keypoints == 21
        assert resolve_model(store, Path(d1.path).name).id == d1.id  # a file name inside the models folder
    assert not list(third.iterdir())


def test_models_folder_setting_default_and_refusals(db_url, tmp_path, capsys, monkeypatch):
    """SQLite keeps models beside the store file unless set; a server store needs the setting (one clear line); a
    --models-dir that contradicts the setting is refused; `init --models-dir` moves it."""
    from app.cli import main
    from app.loop.models_home import models_dir

    monkeypatch.chdir(tmp_path)
    with Store(db_url) as store:
        if store.path is not None:
            assert models_dir(store) == store.path.resolve().parent / "models"
        else:
            with pytest.raises(PipelineError, match=r"no models folder: run `mvboot init --models-dir DIR` once"):
                models_dir(store)
        assert models_dir(store, "lab") == tmp_path / "lab"  # first use: recorded
        assert models_dir(store) == tmp_path / "lab"
        with pytest.raises(PipelineError, match=re.escape(f"--models-dir other: this store keeps its models in "
                                                          f"{tmp_path / 'lab'}; to move them, run `mvboot init")):
            models_dir(store, "other")
        assert models_dir(store, tmp_path / "lab") == tmp_path / "lab"  # the same folder, however written
    (tmp_path / "afile").write_text("")
    assert main(["init", "--db", db_url, "--models-dir", "afile"]) == 1
    assert "is a file, not a folder" in capsys.readouterr().err
    assert main(["init", "--db", db_url, "--models-dir", "moved"]) == 0
    out = capsys.readouterr().out
    assert f"models folder changed from {tmp_path / 'lab'} to {tmp_path / 'moved'}" in out
    with Store(db_url) as store:
        assert models_dir(store) == tmp_path / "moved"
