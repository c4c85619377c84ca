"""The demo's job, idempotent (a rerun reuses what exists): render a small synthetic capture and a T0 set of
synthetic singles, import both, take d0 and start round 0, so that the review UI opens on a ready queue.

`mvboot demo` (app.commands.demo) parses its flags into `DemoOptions`, prints the steps and serves the UI."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.loop.detectors import resolve_model
from app.loop.models_home import models_dir
from app.loop.simulated import simulated_detections
from app.loop.start import start_round
from core.progress import Progress
from core.synth.capture import is_rendered, write_capture, write_singles
from db.panoptic import import_panoptic
from db.singles import import_singles
from db.store import RoundInfo, RoundStatus, Store

ROOT = Path(__file__).resolve().parents[2]
STATIC_D0 = ROOT / "static" / "d0.pt"  # the paper's CPM trained on synthetic singles (bench/train_d0.sh)


@dataclass(frozen=True)
class DemoOptions:
    """What the demo renders and queues; the defaults are `mvboot demo`'s."""

    dir: Path
    rig: str = "dome31"
    views: int | None = None
    frames: int = 60
    width: int = 320
    height: int = 240
    window: int = 2
    n_best: int = 40
    sigma: float = 4.0
    min_avg_inliers: float = 5.0
    model: str | None = None  # d0: a checkpoint or name; None: MediaPipe's network, else STATIC_D0
    t0: int = 150
    seed: int = 0
    simulate: bool = False  # detections = ground truth + noise instead of a detector's
    models_dir: str | None = None


@dataclass
class DemoResult:
    """The open store, round 0 (or the latest finished round), its queue length and how much of it is still to
    review, and the d0 taken."""

    store: Store
    round: RoundInfo
    queue: int
    open: int
    d0: str


def run_demo(opts: DemoOptions, step: Callable[[int, str], None], note: Callable[[str], None],
             progress: Progress | None = None) -> DemoResult:
    """Steps 1-4 of the demo; `step(i, text)` announces each, `note(text)` adds a line under it."""
    work = Path(opts.dir).expanduser().resolve()
    work.mkdir(parents=True, exist_ok=True)

    cap_dir = work / "capture"
    if is_rendered(cap_dir):
        step(1, f"capture: reusing {cap_dir}")
    else:
        step(1, f"capture: rendering {opts.rig} × {opts.frames} frames at {opts.width}x{opts.height} into {cap_dir}")
        write_capture(cap_dir, rig=opts.rig, frames=opts.frames, seed=opts.seed, width=opts.width,
                      height=opts.height, views=opts.views, force=True, progress=progress)
    t0_dir = work / "t0_singles"
    if opts.t0 > 0 and not (t0_dir / "labels.json").exists():
        write_singles(t0_dir, count=opts.t0, seed=opts.seed + 100, size=128, force=True, progress=progress)

    step(2, f"store: {work / 'mvboot.db'}")
    store = Store.open(work / "mvboot.db")
    if opts.models_dir is not None:
        models_dir(store, opts.models_dir)  # where the UI's Retrain writes d1, recorded in the store
    rep = import_panoptic(store, cap_dir)
    note(rep.summary())
    if opts.t0 > 0:
        import_singles(store, t0_dir, created_by="demo")

    d0 = _choose_d0(opts, step, note)
    latest = store.get_round()
    if latest is not None and latest.status == RoundStatus.FINISHED:
        step(4, f"round {latest.index} is finished: the UI offers the next round")
        rnd = latest
    else:
        model = None
        if latest is None:
            model = resolve_model(store, d0).id
            if opts.simulate:
                model = store.add_model("simulated-d0", path=str(STATIC_D0), architecture="simulated",
                                        training_set={"note": "--simulate: detections are ground truth + noise"}).id
                n = simulated_detections(store, rep.capture_id, model, seed=opts.seed)
                note(f"--simulate: {n} detections from ground truth + 1.5 px noise + 5 % outliers")
        step(4, "round 0: detect on every view, triangulate per finger, filter, score, queue")
        rnd = start_round(store, model=model, params={"window": opts.window, "n_best": opts.n_best,
                                                      "sigma": opts.sigma, "min_avg_inliers": opts.min_avg_inliers},
                          progress=progress)
    cands = store.candidates(rnd.index)
    return DemoResult(store, rnd, len(cands), sum(c.decision is None for c in cands), d0)


def _choose_d0(opts: DemoOptions, step: Callable[[int, str], None], note: Callable[[str], None]) -> str:
    """--model, else MediaPipe's network (fetched by the set-up), else the shipped CPM, saying which and why."""
    if opts.model:
        step(3, f"d0: {opts.model}")
        return opts.model
    from app.models import FetchError, resolve_pretrained

    try:
        d0 = str(resolve_pretrained("mediapipe", log=note))
        step(3, "d0: MediaPipe's hand landmark network, converted to torch (fine-tunable)")
    except FetchError as exc:
        d0 = str(STATIC_D0)
        step(3, f"d0: {d0}, the paper's CPM (MediaPipe's network could not be fetched: {exc})")
    return d0
