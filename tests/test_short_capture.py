"""Short captures: the paper's N (100 frames per 3 minutes) queues almost nothing of a few seconds, and round start
says so in one line naming the flags."""

import logging

import numpy as np

from app.loop.detectors import resolve_model
from app.loop.start import SHORT_QUEUE, short_capture_note, start_round
from core.params import BootstrapParams
from db.panoptic import import_panoptic
from db.store import Store
from tests.test_pipeline import gt_detections, world  # noqa: F401 - the module's capture fixture


def test_the_note_names_the_flags_only_where_the_paper_rule_queues_too_little():
    note = short_capture_note(BootstrapParams(), 60, "capture 1")
    assert "--n-best" in note and "--window" in note and "at most 2 of its 60 frames" in note
    assert short_capture_note(BootstrapParams(n_best=10), 60, "c") is None  # the user chose N
    assert short_capture_note(BootstrapParams(), 30 * 60 * 10, "c") is None  # ten minutes: 556 frames
    assert short_capture_note(BootstrapParams(), 30 * 7, "c") is not None  # 7 s: 4 frames
    assert short_capture_note(BootstrapParams(), 30 * 8, "c") is None  # 8 s: 5 frames
    assert short_capture_note(BootstrapParams(), 30 * 60 * 9 // 2 // 10, "c") is None  # 27 s
    assert SHORT_QUEUE == 5


def test_round_start_says_so_and_stores_the_note(world, tmp_path, caplog):  # noqa: F811
    root, cap, singles, d0 = world
    with Store(tmp_path / "s.db") as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        gt_detections(store, cid, model.id, np.random.default_rng(0))
        with caplog.at_level(logging.WARNING, logger="mvboot.loop"):
            rnd = start_round(store, model=str(d0))  # the paper's W = 15 and N on 12 frames
        lines = [r.getMessage() for r in caplog.records if "--n-best" in r.getMessage()]
        assert len(lines) == 1 and "of its 12 frames" in lines[0]
        assert rnd.counts["notes"] == lines and rnd.counts["candidates"] <= 1
        rnd2 = start_round(store, round_index=1, model=str(d0), params={"window": 2, "n_best": 6})
        assert "notes" not in rnd2.counts and rnd2.counts["candidates"] > 1
