"""`mvboot demo --no-serve` end to end on tiny settings, and its idempotency (a rerun reuses everything)."""

from __future__ import annotations

from app.cli import main
from db.store import Store

TINY = ["--frames", "12", "--resolution", "240x180", "--t0", "24", "--no-serve"]


def test_demo_builds_a_queue_and_reruns_idempotently(tmp_path, capsys):
    work = tmp_path / "demo"
    args = ["demo", "--dir", str(work), "--simulate", *TINY]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "[5/5" in out and "frames in the queue" in out
    with Store(work / "mvboot.db") as store:
        rnd = store.get_round(0)
        assert rnd.status == "review"
        queue = [c.id for c in store.candidates(rnd.index)]
        assert len(queue) >= 3
        n_models, n_images = len(store.models()), len(store.images())
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "capture: reusing" in out and "MediaPipe's hand landmark network" in out
    with Store(work / "mvboot.db") as store:
        assert [c.id for c in store.candidates(0)] == queue
        assert len(store.models()) == n_models and len(store.images()) == n_images
        assert len(store.rounds()) == 1
