"""Verdict integrity: a verdict names the state it was made on, stale ones are refused; leases need a heartbeat."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from db.store import StaleVerdictError, Store

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def queue(tmp_path, db_url):
    """A store with one round of 30 queued frames (on each backend)."""
    db = db_url
    store = Store(db)
    cap = store.add_capture("c", tmp_path)
    fr = store.add_frames(cap.id, range(30))
    rnd = store.add_round(0)
    cids = store.set_candidates(rnd.index, list(fr.values()))
    return store, db, rnd.index, cids


def test_stale_tab_cannot_overwrite_a_verdict(queue):
    store, _, rid, _ = queue
    shown = store.next_candidate(rid, "ann")  # the same frame in two tabs of one browser (one reviewer id)
    assert shown.verdict_id is None
    first = store.add_verdict(shown.id, "ann", "accept", based_on=shown.verdict_id)
    with pytest.raises(StaleVerdictError, match="accept by ann"):
        store.add_verdict(shown.id, "ann", "reject", based_on=shown.verdict_id)
    assert [v.decision for v in store.verdict_history(shown.id)] == ["accept"]
    now = store.get_candidate(shown.id)
    assert now.verdict_id == first.id and now.decision == "accept"
    # a verdict made on the current state supersedes as before
    second = store.add_verdict(shown.id, "ann", "reject", based_on=now.verdict_id)
    assert second.supersedes_id == first.id
    # an undo moves the head too: a verdict based on the pre-undo state is stale
    store.undo_last_verdict("ann", rid)
    with pytest.raises(StaleVerdictError, match="withdrawn|undo"):
        store.add_verdict(shown.id, "ann", "accept", based_on=second.id)
    assert [c.verdict_id for c in store.candidates(rid)][0] == store.verdict_history(shown.id)[-1].id


def test_lease_expires_without_heartbeat(queue):
    store, _, rid, _ = queue
    a = store.next_candidate(rid, "ann", lease_seconds=0.6)
    for _ in range(3):  # a live client renews its claim
        time.sleep(0.3)
        assert store.renew_lease(a.id, "ann", lease_seconds=0.6)
    assert store.next_candidate(rid, "bob").id != a.id
    time.sleep(0.8)  # no heartbeat: the claim lapses and the frame goes to the next reviewer
    assert store.next_candidate(rid, "carl").id == a.id
    assert not store.renew_lease(a.id, "ann")  # ann is told her claim is gone
    store.add_verdict(a.id, "carl", "accept")
    assert not store.renew_lease(a.id, "carl")  # decided: nothing left to hold


_RACE = """
import sys, time
from pathlib import Path
sys.path.insert(0, {root!r})
from db.store import StaleVerdictError, Store
s = Store({db!r})
shown = s.candidates({rid})  # both reviewers see the whole queue undecided ...
Path({gate!r}, sys.argv[1]).touch()
while len(list(Path({gate!r}).glob("p*"))) < 2:  # ... before either decides
    time.sleep(0.01)
stored = stale = 0
for c in shown:
    try:
        s.add_verdict(c.id, sys.argv[1], sys.argv[2], based_on=c.verdict_id)
        stored += 1
    except StaleVerdictError:
        stale += 1
print(stored, stale)
"""


def test_two_processes_one_verdict_per_state(queue, tmp_path):
    store, db, rid, cids = queue
    gate = tmp_path / "gate"
    gate.mkdir()
    code = _RACE.format(root=str(ROOT), db=str(db), rid=rid, gate=str(gate))
    procs = [subprocess.Popen([sys.executable, "-c", code, f"p{i}", d], stdout=subprocess.PIPE, text=True)
             for i, d in enumerate(("accept", "reject"))]
    outs = [p.communicate(timeout=120)[0].split() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    stored = sum(int(o[0]) for o in outs)
    stale = sum(int(o[1]) for o in outs)
    # both decided every frame from the same undecided state: one verdict per frame stands, the other was refused
    assert stored == len(cids) and stale == len(cids)
    assert all(len(store.verdict_history(c)) == 1 for c in cids)
    assert len(store.standing_verdicts(rid)) == len(cids)
