"""ChArUco boards and their detection in per-camera videos or image folders.

A board of C × R squares has (C - 1) × (R - 1) inner chessboard corners, numbered row by row as OpenCV does; its
frame has x along the columns, y along the rows and z into the board, in the units of the square size. Detections
of V synchronised sources are stacked as `corners (F, V, N, 2)` pixels (frames × views × corners × xy, pixel-centre
convention), NaN where a corner was not found.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from core.calib import CalibrationInputError
from core.formats.video import count_frames
from core.progress import Progress, tracked

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEFAULT_DICTIONARY = "DICT_4X4_50"
def dictionary_names() -> list[str]:
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


def parse_squares(text: str) -> tuple[int, int]:
    """'7x5' -> (7, 5): columns × rows of squares."""
    try:
        cols, rows = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"--squares {text!r}: expected COLUMNSxROWS, e.g. 7x5") from None
    return cols, rows


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares (columns, rows), square and marker side (world units), ArUco dictionary."""

    squares: tuple[int, int] = (7, 5)
    square_size: float = 4.0
    marker_size: float = 3.0
    dictionary: str = DEFAULT_DICTIONARY

    def __post_init__(self) -> None:
        cols, rows = (int(v) for v in self.squares)
        object.__setattr__(self, "squares", (cols, rows))
        if cols < 2 or rows < 2 or cols * rows > 10_000:
            raise ValueError(f"--squares {cols}x{rows}: a ChArUco board needs at least 2x2 squares")
        if not (np.isfinite(self.square_size) and self.square_size > 0):
            raise ValueError(f"--square-size {self.square_size}: must be a positive length")
        if not (np.isfinite(self.marker_size) and 0 < self.marker_size < self.square_size):
            raise ValueError(f"--marker-size {self.marker_size}: must be positive and smaller than the square "
                             f"size {self.square_size}")
        if self.dictionary not in dictionary_names():
            raise ValueError(f"--dictionary {self.dictionary!r}: not an OpenCV ArUco dictionary "
                             f"(e.g. {DEFAULT_DICTIONARY}, DICT_5X5_100)")
        size = self.aruco_dictionary().bytesList.shape[0]
        if self.n_markers > size:
            raise ValueError(f"--squares {cols}x{rows} needs {self.n_markers} markers; {self.dictionary} has {size}")

    @property
    def n_corners(self) -> int:
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    @property
    def n_markers(self) -> int:
        return self.squares[0] * self.squares[1] // 2

    @property
    def extent(self) -> tuple[float, float]:
        """Board width and height (world units), squares only."""
        return self.squares[0] * self.square_size, self.squares[1] * self.square_size

    def aruco_dictionary(self):
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self):
        return cv2.aruco.CharucoBoard(self.squares, float(self.square_size), float(self.marker_size),
                                      self.aruco_dictionary())

    def object_points(self) -> np.ndarray:
        """(N, 3) inner corners in the board frame."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def to_dict(self) -> dict:
        return {"type": "charuco", "squares": list(self.squares), "square_size": float(self.square_size),
                "marker_size": float(self.marker_size), "dictionary": self.dictionary}

    @classmethod
    def from_dict(cls, d: dict) -> BoardSpec:
        return cls(tuple(d["squares"]), float(d["square_size"]), float(d["marker_size"]),
                   str(d.get("dictionary", DEFAULT_DICTIONARY)))


# -- sources ------------------------------------------------------------------------------------------------
class FrameSource:
    """Frames of one camera: a video file or a folder of images (sorted by name). Names a camera by its stem."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.name = self.path.stem if self.path.is_file() else self.path.name
        self._images: list[Path] = []
        self._cap = None
        if self.path.is_dir():
            self._images = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._images:
                raise CalibrationInputError(f"{self.path}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
            first = cv2.imread(str(self._images[0]), cv2.IMREAD_GRAYSCALE)
            if first is None:
                raise CalibrationInputError(f"{self._images[0]}: cannot be read as an image")
            self.size = (first.shape[1], first.shape[0])
            self.count = len(self._images)
        elif self.path.is_file():
            self._cap = cv2.VideoCapture(str(self.path))
            ok, frame = (self._cap.read() if self._cap.isOpened() else (False, None))
            if not ok or frame is None:
                self._cap.release()
                raise CalibrationInputError(f"{self.path}: cannot be opened as a video")
            self.size = (frame.shape[1], frame.shape[0])
            self.count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            if self.count <= 0:
                self.count = count_frames(self.path)
        else:
            raise CalibrationInputError(f"{self.path}: no such video or folder")

    def frames(self, indices: Sequence[int]) -> Iterable[tuple[int, np.ndarray]]:
        """(index, grey image) for the wanted frame indices (ascending), reading a video once from the start."""
        if self._images:
            for i in indices:
                img = cv2.imread(str(self._images[i]), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise CalibrationInputError(f"{self._images[i]}: cannot be read as an image")
                yield i, img
            return
        wanted = set(int(i) for i in indices)
        last = max(wanted, default=-1)
        cap = cv2.VideoCapture(str(self.path))
        try:
            for i in range(last + 1):
                if i not in wanted:
                    if not cap.grab():
                        return
                    continue
                ok, frame = cap.read()
                if not ok:
                    return
                yield i, cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
        finally:
            cap.release()

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()


def open_sources(paths: Sequence[str | Path]) -> list[FrameSource]:
    """One source per camera: videos, image folders, or a single folder holding one video or folder per camera."""
    paths = [Path(p) for p in paths]
    if len(paths) == 1 and paths[0].is_dir() and not any(p.suffix.lower() in IMAGE_SUFFIXES
                                                         for p in paths[0].iterdir()):
        inner = sorted(p for p in paths[0].iterdir() if not p.name.startswith(".")
                       and (p.is_dir() or p.suffix.lower() in (".mp4", ".avi", ".mkv", ".mov", ".m4v")))
        if not inner:
            raise CalibrationInputError(f"{paths[0]}: holds no images, videos or per-camera folders")
        paths = inner
    sources = [FrameSource(p) for p in paths]
    names = [s.name for s in sources]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CalibrationInputError(f"two inputs are named {dup[0]!r}; each camera's file or folder needs its own "
                                    "name")
    return sources


def sample_frames(count: int, max_frames: int, step: int = 1) -> np.ndarray:
    """Frame indices spread evenly over a video of `count` frames, at most `max_frames`, at least `step` apart."""
    candidates = np.arange(0, max(count, 0), max(int(step), 1))
    if len(candidates) <= max_frames:
        return candidates
    pick = np.unique(np.round(np.linspace(0, len(candidates) - 1, int(max_frames))).astype(int))
    return candidates[pick]


# -- detection ----------------------------------------------------------------------------------------------
@dataclass
class BoardDetections:
    """Board corners of V synchronised cameras over F sampled frames."""

    names: list[str]
    sizes: np.ndarray            # (V, 2) width, height
    frames: np.ndarray           # (F,) frame indices in the sources
    corners: np.ndarray          # (F, V, N, 2) pixels, NaN where not found
    markers: np.ndarray          # (F, V) markers found
    foreign_ids: list[set] = field(default_factory=list)  # per camera: marker ids that are not on the board
    sources: list[str] = field(default_factory=list)

    @property
    def seen(self) -> np.ndarray:
        """(F, V, N) bool."""
        return np.isfinite(self.corners[..., 0])

    @property
    def counts(self) -> np.ndarray:
        """(F, V) corners found."""
        return self.seen.sum(axis=-1)

    def subset(self, views: Sequence[int]) -> BoardDetections:
        views = list(views)
        return BoardDetections([self.names[v] for v in views], self.sizes[views], self.frames,
                               self.corners[:, views], self.markers[:, views],
                               [self.foreign_ids[v] for v in views] if self.foreign_ids else [],
                               [self.sources[v] for v in views] if self.sources else [])

    def save(self, path: str | Path) -> None:
        from core.formats.atomic import atomic_path

        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, names=np.array(self.names), sizes=self.sizes, frames=self.frames,
                                corners=self.corners.astype(np.float32), markers=self.markers)

    @classmethod
    def load(cls, path: str | Path) -> BoardDetections:
        z = np.load(path)
        return cls([str(n) for n in z["names"]], z["sizes"], z["frames"], z["corners"].astype(np.float64),
                   z["markers"], [set() for _ in z["names"]])


def make_detector(spec: BoardSpec):
    params = cv2.aruco.CharucoParameters()
    params.minMarkers = 2  # a corner is interpolated only between two found markers: fewer false corners
    det_params = cv2.aruco.DetectorParameters()
    return cv2.aruco.CharucoDetector(spec.cv_board(), params, det_params)


def detect_image(detector, gray: np.ndarray, n_corners: int, n_markers: int) -> tuple[np.ndarray, int, set]:
    """(corners (N, 2) NaN-filled, markers found, ids found that are not on the board) in one grey image."""
    out = np.full((n_corners, 2), np.nan)
    ch_corners, ch_ids, _, marker_ids = detector.detectBoard(gray)
    found = 0 if marker_ids is None else len(marker_ids)
    foreign = set() if marker_ids is None else {int(i) for i in np.ravel(marker_ids) if i >= n_markers}
    if ch_ids is not None and len(ch_ids):
        ids = np.ravel(ch_ids).astype(int)
        keep = ids < n_corners
        out[ids[keep]] = np.asarray(ch_corners, np.float64).reshape(-1, 2)[keep]
    return out, found, foreign


def detect_sources(sources: Sequence[FrameSource], spec: BoardSpec, max_frames: int = 300, step: int = 1,
                   progress: Progress | None = None) -> BoardDetections:
    """Detect the board in the same sampled frames of every source (synchronised from their first frame)."""
    count = min(s.count for s in sources)
    indices = sample_frames(count, max_frames, step)
    V, F, N = len(sources), len(indices), spec.n_corners
    corners = np.full((F, V, N, 2), np.nan)
    markers = np.zeros((F, V), np.int64)
    foreign: list[set] = [set() for _ in range(V)]
    detector = make_detector(spec)
    row = {int(i): k for k, i in enumerate(indices)}
    for v, src in enumerate(sources):
        for i, gray in tracked(src.frames(indices), F, f"detect {src.name}", progress):
            k = row[i]
            corners[k, v], markers[k, v], bad = detect_image(detector, gray, N, spec.n_markers)
            foreign[v] |= bad
    return BoardDetections([s.name for s in sources], np.array([s.size for s in sources]), indices, corners,
                           markers, foreign, [str(s.path) for s in sources])
