"""The one progress signature: `tracked` reports an iterating step as progress(stage, done, total), and the
renderer's steps report through it."""

from core.progress import tracked
from core.synth.capture import write_singles


def test_tracked_reports_each_item_once_it_is_dealt_with():
    calls = []
    seen = []
    for x in tracked(iter("abc"), 3, "render", lambda *a: calls.append(a)):
        seen.append((x, len(calls)))
    assert [x for x, _ in seen] == ["a", "b", "c"]
    assert calls == [("render", 0, 3), ("render", 1, 3), ("render", 2, 3), ("render", 3, 3)]
    assert [n for _, n in seen] == [1, 2, 3]  # item k is handed out after k reports (0 .. k-1 done)
    assert list(tracked(range(2), 2, "x", None)) == [0, 1]


def test_a_rendering_step_reports_progress(tmp_path):
    calls = []
    write_singles(tmp_path / "s", count=3, seed=0, size=64, force=True, progress=lambda *a: calls.append(a))
    assert calls[0] == ("render", 0, 3) and calls[-1] == ("render", 3, 3) and len(calls) == 4
