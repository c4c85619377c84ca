"""The `unsteady` finger check (core.fingers.temporal): a finger that jumps away from its shape in the frames around
it is flagged with a reason; smoothly moving hands, whole-hand motion, other units, frame steps and orders are not
mistaken for it; without neighbours or frame numbers nothing is flagged."""

import numpy as np
import pytest

from core.fingers.checks import check_fingers
from core.fingers.rules import FingerCheckParams
from core.fingers.temporal import neighbour_rows, palm_coordinates, temporal_deviation, unsteady_fingers
from core.skeleton import FINGERS
from core.synth.motion import make_sequence
from tests.test_finger_checks import hands

THUMB, INDEX, MIDDLE, RING, LITTLE = range(5)
P = FingerCheckParams()


def track(frames: int = 60, seed: int = 0, noise_cm: float = 0.25) -> np.ndarray:
    """(F, 21, 3) a smoothly moving synthetic right hand (cm) with triangulation-like joint noise."""
    rng = np.random.default_rng(seed)
    X = make_sequence(rng, frames).hands[0].joints
    return X + rng.normal(0.0, noise_cm, X.shape)


def lay_on(X: np.ndarray, frame: int, finger: int, onto: int) -> np.ndarray:
    """X with `finger`'s three joints past its base drawn on `onto`'s in one frame, as a detector that draws two
    fingers on one real finger."""
    out = X.copy()
    out[frame, list(FINGERS[finger][1:])] = X[frame, list(FINGERS[onto][1:])]
    return out


def unsteady(X: np.ndarray, frame_numbers: np.ndarray) -> np.ndarray:
    return unsteady_fingers(X, frame_numbers, P.unsteady_ratio, P.unsteady_floor, P.unsteady_reach)[0]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_smooth_hands_are_not_flagged(seed):
    """A hand that moves, turns and changes its pose smoothly, with noise: at most 1 % of its fingers flagged."""
    X = track(seed=seed)
    assert unsteady(X, np.arange(len(X))).mean() <= 0.01


@pytest.mark.parametrize("finger,onto", [(LITTLE, INDEX), (INDEX, RING), (THUMB, INDEX)])
def test_a_finger_drawn_on_another_in_one_frame_is_flagged(finger, onto):
    """The finger that jumps is flagged in that frame, with a reason that says so; its neighbours are not."""
    X = track(seed=5)
    bad = lay_on(X, 30, finger, onto)
    flags = check_fingers(bad, frame_numbers=np.arange(len(X)))
    hit = flags.by_check["unsteady"]
    assert hit[30, finger]
    assert "jumps" in flags.reasons[30][("thumb", "index", "middle", "ring", "little")[finger]]
    assert hit.sum() <= 2  # the jump may also stand out in the finger drawn on, never elsewhere
    assert not check_fingers(X, frame_numbers=np.arange(len(X))).by_check["unsteady"][30].any()


def test_a_short_wrong_episode_is_flagged_in_each_of_its_frames():
    """Two consecutive wrong frames: the median of ±2 neighbours still follows the real finger."""
    X = track(seed=6)
    bad = lay_on(lay_on(X, 20, LITTLE, INDEX), 21, LITTLE, INDEX)
    assert unsteady(bad, np.arange(len(X)))[[20, 21], LITTLE].all()


def test_whole_hand_motion_units_and_frame_order_change_nothing():
    """Moving and turning every hand, other world units, frames in another order or with another frame step give
    the same flags: the check works in the palm's frame, in palm lengths, against the capture's own typical."""
    X = lay_on(track(seed=7), 25, RING, THUMB)
    fn = np.arange(len(X))
    ref = unsteady(X, fn)
    assert ref[25, RING]
    rng = np.random.default_rng(0)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    assert (unsteady(X @ q.T + 1000.0, fn) == ref).all()
    assert (unsteady(X * 0.01, fn) == ref).all()
    assert (unsteady(X, fn * 5 + 100) == ref).all()
    perm = rng.permutation(len(X))
    assert (unsteady(X[perm], fn[perm]) == ref[perm]).all()


def test_no_neighbours_no_flag():
    """A frame far from any other (a gap in the capture), hands with a missing finger, too few frames to know the
    capture's typical change, or no frame numbers: nothing flagged, no error."""
    X = lay_on(track(seed=8), 30, LITTLE, INDEX)
    fn = np.arange(len(X))
    fn[30] = 500  # now alone
    assert not unsteady(X, fn)[30].any()
    missing = X.copy()
    missing[:, list(FINGERS[LITTLE][1:])] = np.nan
    dev = temporal_deviation(missing, np.arange(len(X)))
    assert np.isnan(dev[:, LITTLE]).all() and np.isfinite(dev[2:-2, INDEX]).all()
    assert not unsteady(missing, np.arange(len(X)))[:, LITTLE].any()
    assert not unsteady(X[25:29], np.arange(4)).any()  # 4 frames: no typical change to judge by
    assert not check_fingers(X).by_check["unsteady"].any()
    assert unsteady(X[:0], np.arange(0)).shape == (0, 5)


def test_independent_hands_are_not_taken_for_a_sequence():
    """Frames far apart in time (independent random hands, each in its own pose): the typical change is large, so
    nothing is flagged, though every finger differs from its neighbours."""
    X = hands(40, seed=7, pose="open")  # one of them stands out by > ratio × the typical change
    fl, dev, rel = unsteady_fingers(X, np.arange(40), P.unsteady_ratio, P.unsteady_floor)
    assert np.nanmedian(dev) > 0.25 and ((rel > P.unsteady_ratio) & (dev > P.unsteady_floor)).any()
    assert not fl.any()


def test_neighbour_rows_follow_frame_order_and_the_capture_step():
    """Neighbours are the nearest frames in frame order, within reach × the capture's usual step."""
    fn = np.array([40, 0, 10, 20, 30, 90])
    rows = neighbour_rows(fn, 1)
    assert rows.shape == (6, 2)
    assert list(rows[2]) == [1, 3]  # frame 10: frames 0 and 20
    assert list(rows[1]) == [-1, 2]  # frame 0: none before
    assert list(rows[5]) == [-1, -1]  # frame 90: 50 after frame 40, beyond one step of 10


def test_palm_coordinates_put_the_wrist_at_the_origin_in_palm_lengths():
    X = track(frames=5, seed=9, noise_cm=0.0)
    Y = palm_coordinates(X)
    assert np.allclose(Y[:, 0], 0.0)
    knuckles = np.linalg.norm(Y[:, [5, 9, 13, 17]], axis=-1)
    assert np.allclose(np.median(knuckles, axis=1), 1.0)
    assert (Y[:, 9, 0] > 0.8).all()  # the middle knuckle lies forward, along x
    assert (Y[:, 5, 1] > Y[:, 17, 1]).all()  # the index side is +y
