"""Review load: R reviewer processes each claim and decide F frames of one queue at once, on SQLite and PostgreSQL.

    OMP_NUM_THREADS=1 .venv/bin/python bench/review_load.py [--backend sqlite|postgresql|both] [--reviewers 8]
        [--frames 200] [--time-limit 300] [--db URL] [--out results.json]

Each reviewer is its own process with its own Store (engine and connections), doing what a Verify keypress does
in the store: `next_candidate` (claim the best open frame under a lease) then `add_verdict(..., based_on=...)`
(decide it, refused if stale), until it has decided F frames. The queue holds R × F frames, so every frame is
decided exactly once when nothing goes wrong. Reported per backend: verdicts/s over the whole run (from the start
signal to the last reviewer done), and the median and 95th percentile of one claim + verdict. Checked: no frame
was served to two reviewers, every verdict a reviewer was told is stored is in the store (none lost), each frame
has exactly one verdict, and nothing is left open. Exit status 1 when a check fails.

Loopback only: PostgreSQL is a throwaway server on 127.0.0.1 (tests/postgres.py, fsync on, like SQLite's
synchronous=FULL), or `--db URL` naming a server on this machine (localhost, 127.0.0.1, ::1 or a unix socket;
the bench writes a new capture and round 0 into it, so give it an empty database). Bounded: at most 64
reviewers and 5,000 frames each; a run that passes --time-limit stops its reviewers and fails the checks.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sqlalchemy import func, select  # noqa: E402
from sqlalchemy.engine import make_url  # noqa: E402

from db.models import Candidate, Verdict  # noqa: E402
from db.store import Store  # noqa: E402

LOOPBACK = {None, "", "localhost", "127.0.0.1", "::1"}
MAX_REVIEWERS, MAX_FRAMES = 64, 5000


def build_queue(url: str, n_frames: int, root: Path) -> int:
    """A capture of `n_frames` frames and round 0 queueing all of them; the round id."""
    with Store(url) as store:
        cap = store.add_capture("review-load", root)
        frames = store.add_frames(cap.id, range(n_frames))
        rnd = store.add_round(0, params={"source": "bench/review_load.py"})
        store.set_candidates(rnd.index, list(frames.values()))
        return rnd.index


def reviewer(url: str, round_index: int, name: str, frames: int, deadline: float, start, results) -> None:
    """One reviewer process: claim and decide `frames` frames (every fifth rejected), or stop at `deadline`."""
    import logging

    logging.getLogger("mvboot.store").setLevel(logging.ERROR)  # SQLite's lock waits are the point here, not news
    decided: list[tuple[int, int, float]] = []  # (candidate id, verdict id, seconds for claim + verdict)
    error = None
    try:
        store = Store(url, create=False)
        start.wait()
        while len(decided) < frames and time.time() < deadline:
            t0 = time.perf_counter()
            c = store.next_candidate(round_index, name)
            if c is None:
                break
            decision = "reject" if len(decided) % 5 == 4 else "accept"
            v = store.add_verdict(c.id, name, decision, based_on=c.verdict_id, seconds=0.0)
            decided.append((c.id, v.id, time.perf_counter() - t0))
        store.close()
    except Exception as exc:  # reported by the parent; the checks then fail
        error = f"{type(exc).__name__}: {exc}"
    results.put((name, decided, error, time.time()))


def run_load(url: str, reviewers: int, frames: int, time_limit: float, root: Path) -> dict:
    round_index = build_queue(url, reviewers * frames, root)
    ctx = mp.get_context("spawn")
    start, results = ctx.Barrier(reviewers + 1), ctx.Queue()
    deadline = time.time() + time_limit
    procs = [ctx.Process(target=reviewer, args=(url, round_index, f"r{i}", frames, deadline, start, results))
             for i in range(reviewers)]
    for p in procs:
        p.start()
    start.wait(timeout=max(1.0, deadline - time.time()))  # every reviewer has opened its store
    t_start = time.time()
    got, errors = {}, []
    while len(got) < reviewers and time.time() < deadline + 10:
        try:
            name, decided, error, t_end = results.get(timeout=1.0)
        except Exception:  # queue.Empty: a reviewer still at work (or dead: the deadline ends the wait)
            continue
        got[name] = (decided, t_end)
        if error:
            errors.append(f"{name}: {error}")
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():
            p.terminate()
            errors.append(f"{p.name}: still running at the time limit, stopped")
    return summarise(url, round_index, reviewers, frames, got, errors, t_start)


def summarise(url: str, round_index: int, reviewers: int, frames: int, got: dict, errors: list[str],
              t_start: float) -> dict:
    served = [cid for decided, _ in got.values() for cid, _, _ in decided]
    told = {vid for decided, _ in got.values() for _, vid, _ in decided}
    per_call = [dt for decided, _ in got.values() for _, _, dt in decided]
    wall = max((t_end for _, t_end in got.values()), default=t_start) - t_start
    with Store(url, create=False) as store, store.session() as s:
        stored = set(s.scalars(select(Verdict.id).join(Candidate).where(Candidate.round_id == round_index)))
        per_candidate = list(s.scalars(select(func.count()).select_from(Verdict).join(Candidate)
                                       .where(Candidate.round_id == round_index).group_by(Verdict.candidate_id)))
        still_open = s.scalar(select(func.count()).select_from(Candidate).where(
            Candidate.round_id == round_index, Candidate.decision.is_(None)))
    checks = {
        "every reviewer reported": len(got) == reviewers and not errors,
        "no frame served twice": len(served) == len(set(served)),
        "no verdict lost": told <= stored and len(stored) == len(told),
        "one verdict per frame": len(per_candidate) == reviewers * frames and set(per_candidate) == {1},
        "nothing left open": still_open == 0,
    }
    q = statistics.quantiles(per_call, n=20) if len(per_call) >= 20 else [float("nan")] * 19
    return {"url": make_url(url).render_as_string(hide_password=True), "reviewers": reviewers, "frames": frames,
            "verdicts": len(told), "seconds": round(wall, 3), "verdicts_per_s": round(len(told) / wall, 1)
            if wall > 0 else None, "claim_verdict_ms_p50": round(statistics.median(per_call) * 1e3, 1)
            if per_call else None, "claim_verdict_ms_p95": round(q[18] * 1e3, 1), "checks": checks,
            "errors": errors[:5], "ok": all(checks.values())}


def check_loopback(url: str) -> None:
    u = make_url(url)
    host = u.host or u.query.get("host")
    if host not in LOOPBACK and not str(host).startswith("/"):
        raise SystemExit(f"--db {u.render_as_string(hide_password=True)}: host {host!r} is not this machine; "
                         "the load bench runs on loopback only")


def backends(a, workdir: Path):
    """(name, url, cleanup) per backend to run."""
    if a.db:
        check_loopback(a.db)
        name = make_url(a.db).get_backend_name()
        yield name, a.db, lambda: None
        return
    if a.backend in ("sqlite", "both"):
        yield "sqlite", f"sqlite:///{workdir / 'load.db'}", lambda: None
    if a.backend in ("postgresql", "both"):
        from tests.postgres import PostgresServer

        server = PostgresServer.start(durable=True, max_connections=max(100, 8 * a.reviewers))
        yield "postgresql", server.create_database("load"), server.stop


def bounded(lo: int, hi: int):
    def parse(text: str) -> int:
        v = int(text)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text!r}: must be an integer from {lo} to {hi}")
        return v

    return parse


def write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=("sqlite", "postgresql", "both"), default="both")
    ap.add_argument("--reviewers", type=bounded(1, MAX_REVIEWERS), default=8)
    ap.add_argument("--frames", type=bounded(1, MAX_FRAMES), default=200, help="frames each reviewer decides")
    ap.add_argument("--time-limit", type=float, default=300.0, help="seconds per backend before reviewers stop")
    ap.add_argument("--db", default=None, help="an empty store URL on this machine instead of --backend")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="mvboot-load-") as tmp:
        for name, url, cleanup in backends(a, Path(tmp)):
            try:
                res = run_load(url, a.reviewers, a.frames, a.time_limit, Path(tmp))
            finally:
                cleanup()
            res["backend"] = name
            rows.append(res)
            failed = [k for k, ok in res["checks"].items() if not ok]
            print(f"{name}: {res['verdicts']} verdicts by {a.reviewers} reviewers in {res['seconds']:.2f} s = "
                  f"{res['verdicts_per_s']} verdicts/s; claim + verdict median {res['claim_verdict_ms_p50']} ms, "
                  f"p95 {res['claim_verdict_ms_p95']} ms; " + ("checks passed" if not failed else
                                                              f"FAILED: {', '.join(failed)} {res['errors']}"),
                  flush=True)
    print("\n| backend | reviewers × frames | verdicts | seconds | verdicts/s | claim + verdict p50 / p95 (ms) "
          "| served twice | lost |\n|--|--|--|--|--|--|--|--|")
    for r in rows:
        c = r["checks"]
        print(f"| {r['backend']} | {r['reviewers']} × {r['frames']} | {r['verdicts']} | {r['seconds']:.2f} | "
              f"{r['verdicts_per_s']} | {r['claim_verdict_ms_p50']} / {r['claim_verdict_ms_p95']} | "
              f"{'none' if c['no frame served twice'] else 'YES'} | {'none' if c['no verdict lost'] else 'YES'} |")
    if a.out:
        write_json(Path(a.out), rows)
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
