"""`mvboot round start|finish|report`, `mvboot review --auto`, `mvboot bootstrap --rounds K --auto`."""

from __future__ import annotations

import argparse
import json
import sys

from app.cluster.options import add_ray_arguments, ray_detection
from app.commands.common import (
    EPOCHS,
    ID,
    PIXELS,
    ROUND,
    TqdmProgress,
    add_db_argument,
    add_models_dir_argument,
    bound_type,
    loop_errors,
    number,
    open_store,
    parse_hands,
)
from core.params import FINGER_BOUNDS, PARAM_BOUNDS, finger_flag, param_flag

_BLEND_NUMBER = number(float, 0.0, 1.0, lo_open=True)


def BLEND(text: str) -> float | str:  # noqa: N802 - an argparse type, named like the others
    """'auto' (the default, which argparse passes through the type too) or a number in (0, 1]."""
    return text if text == "auto" else _BLEND_NUMBER(text)


BLEND_HELP = ("d_{i+1} = (1 - A) d0 + A (d_i fine-tuned), A in (0, 1]; 1: the fine-tuned network alone "
              "(default: 0.5 for MediaPipe's networks, 1 for the CPM)")

ACCEPT_WORSE_HELP = ("take d_{i+1} even where validation on the held-out labels finds it worse than d_i (by default "
                     "the next round then starts from d_i)")

SHARE = number(float, 0.0, 0.9)
HOLDOUT_HELP = ("share of the round's accepted frames held out of training to validate d_{i+1} against d_i "
                "(whole frames, at least 6; default 0.15, and 0.15 of T0)")

_PARAM_FLAGS = tuple(PARAM_BOUNDS)  # every numeric BootstrapParams field is a flag, checked by its bound
ROUNDS = number(int, 1, 1000)
INTERRUPTED = 130  # a command ended by Ctrl-C, as the shell reports it (128 + SIGINT)


def REVIEWER(text: str) -> str:  # noqa: N802 - an argparse type, named like the others
    """A reviewer name of at most the store's MAX_REVIEWER characters (refused before the store is opened)."""
    from db.store.review import MAX_REVIEWER

    if len(text) > MAX_REVIEWER:
        raise argparse.ArgumentTypeError(f"{text[:20]!r}... is {len(text)} characters: at most {MAX_REVIEWER}")
    return text


def _params(args) -> dict:
    out = {k: getattr(args, k) for k in _PARAM_FLAGS if getattr(args, k, None) is not None}
    fingers = {k: getattr(args, f"finger_{k}") for k in (*FINGER_BOUNDS, "verifier")
               if getattr(args, f"finger_{k}", None) is not None}
    if fingers:
        out["finger_checks"] = fingers
    return out


def _add_params(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("round parameters (defaults: the paper's; stored with the round)")
    for name in _PARAM_FLAGS:
        bound = PARAM_BOUNDS[name]
        g.add_argument(param_flag(name), dest=name, type=bound_type(bound), default=None,
                       metavar=bound.kind.__name__.upper(), help=bound.describe())
    f = p.add_argument_group("per-finger checks (core.fingers.rules.FingerCheckParams; stored with the round)")
    for name, bound in FINGER_BOUNDS.items():
        f.add_argument(finger_flag(name), dest=f"finger_{name}", type=bound_type(bound), default=None,
                       metavar=bound.kind.__name__.upper(), help=bound.describe())
    f.add_argument("--finger-verifier", dest="finger_verifier", action=argparse.BooleanOptionalAction, default=None,
                   help="also run the learned per-finger verifier (off by default)")
    p.add_argument("--hands", default="right", help="comma-separated: right,left")
    p.add_argument("--capture", type=ID, action="append", default=None, help="capture id (repeat; default all)")
    p.add_argument("--no-progress", action="store_true")


def register(subparsers) -> None:
    p = subparsers.add_parser("round", help="one bootstrapping round: start (detect, triangulate, rank) or finish")
    sub = p.add_subparsers(dest="round_command", metavar="ACTION", required=True)
    q = sub.add_parser("start", help="detect every view, triangulate per finger, filter, score, queue the N best")
    add_db_argument(q)
    q.add_argument("--round", type=ROUND, default=None, help="round index (default: the latest open, else next)")
    q.add_argument("--model", default=None, help="detector: model id, name or checkpoint path (default: previous)")
    _add_params(q)
    add_ray_arguments(q)
    q.set_defaults(func=cmd_round_start)
    q = sub.add_parser("finish", help="build T_{i+1} from accepted frames and train d_{i+1} on T0 ∪ T_{i+1}")
    add_db_argument(q)
    q.add_argument("--round", type=ROUND, default=None)
    q.add_argument("--epochs", type=EPOCHS, default=4)
    q.add_argument("--blend", type=BLEND, default="auto", metavar="A", help=BLEND_HELP)
    q.add_argument("--eval-capture", type=ID, action="append", default=None,
                   help="synthetic capture id to measure PCK before/after on (repeat)")
    q.add_argument("--accept-worse", action="store_true", help=ACCEPT_WORSE_HELP)
    q.add_argument("--holdout-share", type=SHARE, default=None, metavar="S", help=HOLDOUT_HELP)
    add_models_dir_argument(q)
    q.add_argument("--no-progress", action="store_true")
    q.set_defaults(func=cmd_round_finish)
    q = sub.add_parser("unlock", help="clear the `round finish` lock of a finish that was killed (asks first); the "
                                      "round goes back to review")
    add_db_argument(q)
    q.add_argument("--round", type=ROUND, default=None, help="round index (default: the latest)")
    q.add_argument("--yes", action="store_true", help="do not ask (needed when stdin is not a terminal)")
    q.set_defaults(func=cmd_round_unlock)
    q = sub.add_parser("report", help="shadow mode: labels and false triangulations against ground truth")
    add_db_argument(q)
    q.add_argument("--round", type=ROUND, default=None)
    q.set_defaults(func=cmd_round_report)

    p = subparsers.add_parser("review", help="review the round's queue (interactive review: `mvboot serve`)")
    add_db_argument(p)
    p.add_argument("--auto", action="store_true", help="verdicts from the filters alone (headless runs)")
    p.add_argument("--simulated", type=PIXELS, default=None, metavar="PX",
                   help="shadow mode on synthetic captures: a stand-in for the person, judging against the truth "
                        "(fingers drawn more than PX off are rejected)")
    p.add_argument("--round", type=ROUND, default=None)
    p.add_argument("--reviewer", type=REVIEWER, default=None,
                   help="name recorded with the verdicts (default: auto / simulated)")
    p.set_defaults(func=cmd_review)

    p = subparsers.add_parser("bootstrap", help="K rounds of start, review and finish")
    add_db_argument(p)
    p.add_argument("--rounds", type=ROUNDS, default=1)
    p.add_argument("--auto", action="store_true", help="review by the filters alone")
    p.add_argument("--simulated", type=PIXELS, default=None, metavar="PX",
                   help="shadow mode: review by the simulated reviewer instead (synthetic captures; see `review`)")
    p.add_argument("--model", default=None, help="d0 for the first round (model id, name or checkpoint path)")
    p.add_argument("--epochs", type=EPOCHS, default=4)
    p.add_argument("--blend", type=BLEND, default="auto", metavar="A", help=BLEND_HELP)
    p.add_argument("--eval-capture", type=ID, action="append", default=None)
    p.add_argument("--accept-worse", action="store_true", help=ACCEPT_WORSE_HELP)
    p.add_argument("--holdout-share", type=SHARE, default=None, metavar="S", help=HOLDOUT_HELP)
    add_models_dir_argument(p)
    _add_params(p)
    add_ray_arguments(p)
    p.set_defaults(func=cmd_bootstrap)


def _print_round(rnd) -> None:
    print(json.dumps({"round": rnd.index, "status": rnd.status, "model_in": rnd.model_in_id,
                      "model_out": rnd.model_out_id, "counts": rnd.counts, "metrics": rnd.metrics}, indent=1))


# The loop's modules load torch and OpenCV: imported when a command runs, so `mvboot --help` stays quick.
def _start(store, args, progress, model=None, cluster=None):
    from app.loop.start import start_round

    return start_round(store, round_index=getattr(args, "round", None), model=model, capture_ids=args.capture,
                       params=_params(args), hands=parse_hands(args.hands), progress=progress,
                       backends=cluster.for_model if cluster is not None else None)


def _finish(store, args, progress, round_index):
    from app.loop.finish import finish_round, validation_line

    rnd = finish_round(store, round_index, epochs=args.epochs, progress=progress, eval_capture_ids=args.eval_capture,
                       blend=args.blend, models_dir=args.models_dir, accept_worse=args.accept_worse,
                       **({} if args.holdout_share is None else {"holdout_share": args.holdout_share}))
    report = (rnd.metrics or {}).get("validation")
    if report:
        print(("warning: " if report.get("rejected") else "") + validation_line(report), file=sys.stderr, flush=True)
    return rnd


def cmd_round_start(args) -> int:
    prog = TqdmProgress(not args.no_progress)
    try:
        with ray_detection(args) as cluster, open_store(args) as store, loop_errors(prog):
            rnd = _start(store, args, prog, model=args.model, cluster=cluster)
    except KeyboardInterrupt:  # start_round has put the round back; the detections stored so far stay
        print("mvboot round start: interrupted; rerun `mvboot round start` to continue", file=sys.stderr)
        return INTERRUPTED
    _print_round(rnd)
    return 0


def cmd_round_finish(args) -> int:
    prog = TqdmProgress(not args.no_progress)
    with open_store(args) as store, loop_errors(prog):
        rnd = _finish(store, args, prog, args.round)
    _print_round(rnd)
    return 0


def cmd_round_unlock(args) -> int:
    """Clear a round's finish lock by hand, after a confirmation, and put a round left 'training' back in review."""
    from app.loop.common import open_round
    from db.store import RoundStatus
    from db.store.locks import clear_lock, describe, live_local_holder, lock_holder

    with open_store(args) as store, loop_errors():
        rnd = open_round(store, args.round)
        name = f"round_finish:{rnd.index}"
        held = lock_holder(store, name)
        if held is None and rnd.status != RoundStatus.TRAINING:
            print(f"round {rnd.index}: no `round finish` lock to clear (the round is {rnd.status})")
            return 0
        holder, now = held if held is not None else ({}, None)
        if held is not None and live_local_holder(holder):
            raise ValueError(f"round {rnd.index}: `round finish` runs in {describe(holder, now)}, which is alive on "
                             "this host; wait for it or stop it, instead of unlocking")
        what = (f"round {rnd.index}: `round finish` lock of {describe(holder, now)}" if held is not None
                else f"round {rnd.index} is training with no `round finish` lock")
        if not args.yes:
            if not sys.stdin.isatty():
                raise ValueError(f"{what}; stdin is not a terminal, so nothing was asked: pass --yes to clear it "
                                 "(only once that process is gone)")
            answer = input(f"{what}. Only if that process is gone: clear it and put the round back in review? [y/N] ")
            if answer.strip().lower() not in ("y", "yes"):
                print(f"round {rnd.index}: left as it is", file=sys.stderr)
                return 1
        with store.transaction():  # the lock and the round's status change together
            if held is not None and not clear_lock(store, name, holder):
                raise ValueError(f"round {rnd.index}: its lock changed meanwhile; nothing cleared (rerun "
                                 "`mvboot round unlock` to see who holds it now)")
            cur = store.get_round(rnd.index)
            reopened = cur.status == RoundStatus.TRAINING
            if reopened:
                store.update_round(cur.index, status=RoundStatus.REVIEW, metrics={
                    "train_error": f"training stopped ({describe(holder, now) if held else 'no lock'}); "
                                   "its lock was cleared by hand"})
    print(f"round {rnd.index}: lock cleared" + ("; the round is in review: rerun `mvboot round finish` to train it"
                                                if reopened else f" (the round is {cur.status})"))
    return 0


def cmd_round_report(args) -> int:
    from app.loop.shadow import shadow_report

    with open_store(args) as store, loop_errors():
        rnd = store.get_round(args.round) if args.round is not None else store.get_round()
        if rnd is None:
            raise ValueError("no round yet")
        print(json.dumps(shadow_report(store, rnd.index), indent=1))
    return 0


def _headless_review(args, command: str):
    """review(store, round_index) for --auto or --simulated PX; None when neither is given (a person reviews)."""
    from app.loop.review import auto_review, simulated_review

    if args.auto and args.simulated is not None:
        raise ValueError(f"{command}: choose --auto or --simulated PX, not both")
    name = getattr(args, "reviewer", None)
    if args.auto:
        return lambda store, index: auto_review(store, index, reviewer=name or "auto")
    if args.simulated is not None:
        return lambda store, index: simulated_review(store, index, max_finger_px=args.simulated,
                                                     reviewer=name or "simulated")
    return None


def cmd_review(args) -> int:
    review = _headless_review(args, "review")
    if review is None:
        print("interactive review runs in the browser: mvboot serve --db PATH", file=sys.stderr)
        return 2
    with open_store(args) as store, loop_errors():
        out = review(store, args.round)
    print(json.dumps(out))
    return 0


def cmd_bootstrap(args) -> int:
    review = _headless_review(args, "bootstrap")
    if review is None:
        raise ValueError("bootstrap without --auto (or --simulated PX) needs a person: run `mvboot round start`, "
                         "review in `mvboot serve`, then `mvboot round finish`")
    prog = TqdmProgress(not getattr(args, "no_progress", False))
    with ray_detection(args) as cluster, open_store(args) as store, loop_errors(prog):
        for k in range(args.rounds):
            rnd = _start(store, args, prog, model=args.model if k == 0 else None, cluster=cluster)
            review(store, rnd.index)
            rnd = _finish(store, args, prog, rnd.index)
            prog.close()
            _print_round(rnd)
    return 0
