"""Frame rendering for the Verify view: every view of a candidate as a small crop around the hand, with the
reprojected skeleton (one colour per finger), the inlier views framed green and each view's residual.

Fast path (≤ 50 ms for V = 31, see bench/ui_frame.py): decoded images are cached (LRU by bytes), the crop is cut
first with one `cv2.warpAffine` straight into the tile (so drawing and encoding touch only tile pixels), raw crops
are cached per triangulation (a toggle redraws without touching the full images) and the next candidates are
prefetched in a background thread. Tiles are small JPEGs shown as one HTML grid of data URIs.
"""

from __future__ import annotations

import base64
import html
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from time import perf_counter

import cv2
import numpy as np

from app.ui.images import ImageCache, encode_jpeg, read_rgb, reduce_factor
from app.ui.tiles import (
    RESIDUAL_CSS,
    crop_boxes,
    draw_detections,
    draw_skeleton,
    residual_class,
    tile_affine,
    to_tile,
    worst_first,
)
from core.camera import Rig
from core.correction import CorrectedHand
from core.draw import draw_hand
from core.reprojection import median_per_view
from core.skeleton import KEYPOINT_NAMES
from db.store import CandidateInfo, StoredTriangulations

TILE = 144
INLIER_RGB = (40, 200, 70)
OUTLIER_RGB = (90, 90, 90)
BACKGROUND = (32, 32, 32)
ZOOM_MIN, ZOOM_MAX = 480, 960  # side (px) of an enlarged view: its crop at native resolution, within these bounds



def zoom_side(fr: FrameData, v: int) -> int:
    """Side (px) of view v's enlarged image: its crop at native resolution, within ZOOM_MIN..ZOOM_MAX."""
    return int(np.clip(round(float(fr.boxes[v, 2])), ZOOM_MIN, ZOOM_MAX))


def zoom_affine(fr: FrameData, v: int) -> np.ndarray:
    """(2, 3) image → enlarged-view pixel map of view v."""
    return tile_affine(fr.boxes[v], zoom_side(fr, v))


ZOOM_LABEL = "Enlarged view"  # the Verify text field a click on a tile writes the view's index into


def _set_field_js(value_js: str, label: str = ZOOM_LABEL) -> str:
    """Inline JS (for an onclick attribute): write `value_js` into the text field `label` of viser's panel and fire
    its input event, which reaches the server as the field's on_update."""
    return ("const l=[...document.querySelectorAll('label')].find(e=>e.textContent.trim()==='" + label + "');"
            "let e=l;while(e&&!e.querySelector('input'))e=e.parentElement;if(!e)return;"
            "const i=e.querySelector('input');"
            "Object.getOwnPropertyDescriptor(HTMLInputElement.prototype,'value').set.call(i," + value_js + ");"
            "i.dispatchEvent(new Event('input',{bubbles:true}));")


# one handler on the grid: the clicked tile's view index
_ZOOM_ONCLICK = ("(function(ev){const t=ev.target.closest('[data-view]');if(!t)return;"
                 + _set_field_js("t.dataset.view") + "})(event)")
_UNZOOM_ONCLICK = "(function(){" + _set_field_js("''") + "})()"


@dataclass
class LoadedCapture:
    """What the UI needs of a capture, loaded once: rig, image paths on the (F, V) grid, sizes."""

    capture_id: int
    rig: Rig
    names: list[str]
    frame_row: dict[int, int]
    paths: list[list[str | None]]
    image_ids: np.ndarray
    sizes: np.ndarray  # (V, 2)
    unit_m: float


def load_capture(store, capture_id: int) -> LoadedCapture:
    rig = store.rig(capture_id)
    grid = store.image_grid(capture_id)
    cap = store.get_capture(capture_id)
    return LoadedCapture(capture_id, rig, list(rig.names), {int(f): i for i, f in enumerate(grid.frame_ids)},
                       grid.paths, grid.image_ids, np.array([[c.width, c.height] for c in rig]),
                       cap.unit_m)


@dataclass
class FrameData:
    """A claimed candidate and the triangulated hand it shows (its one row of the store's record), with what the
    Verify view draws of it: projections, crop boxes and image paths (V views)."""

    candidate: CandidateInfo
    triangulation: StoredTriangulations  # one row: the candidate's triangulation
    proj: np.ndarray  # (V, 21, 2)
    boxes: np.ndarray  # (V, 3)
    paths: list[str | None]
    names: list[str]
    detections: np.ndarray | None = None  # (V, 21, 2)
    sigma: float = 4.0  # the round's inlier threshold (px), for colouring residuals
    correction: CorrectedHand | None = None  # the hand as the reviewer corrected it (then drawn instead)
    revision: int = 0  # how many corrections the drawing shows (a drawn grid is cached per revision)

    def corrected(self, hand: CorrectedHand, rig: Rig, revision: int) -> FrameData:
        """This frame showing a corrected hand: projections from its points, the crop boxes kept (tiles stay put)."""
        return replace(self, correction=hand, proj=rig.project(hand.points3d), revision=int(revision))

    @property
    def points3d(self) -> np.ndarray:
        """(21, 3) the hand shown: corrected, else as triangulated."""
        return self.triangulation.tri.points3d[0] if self.correction is None else self.correction.points3d

    @property
    def inliers(self) -> np.ndarray:
        """(V, 21) inlier views of each joint of the hand shown."""
        return self.triangulation.tri.inliers[0] if self.correction is None else self.correction.inliers

    @property
    def residuals(self) -> np.ndarray:
        """(V, 21) px of the hand shown against each view's detection (or the reviewer's click)."""
        return self.triangulation.tri.residuals[0] if self.correction is None else self.correction.residuals

    @property
    def filters(self) -> dict:
        """The filter record of the shown triangulation: {filter name: {"ok", "value", "reason"}}."""
        return dict(self.triangulation.filters[0] or {})

    @property
    def flagged_fingers(self) -> dict[str, str]:
        """{finger name: reason} the per-finger checks marked wrong (the 'fingers' filter record), if any."""
        rec = self.filters.get("fingers")
        flagged = rec.get("flagged") if isinstance(rec, dict) else None
        return {str(k): str(v) for k, v in flagged.items()} if isinstance(flagged, dict) else {}

    @property
    def views(self) -> int:
        return len(self.names)

    @property
    def inlier_views(self) -> np.ndarray:
        return self.inliers.any(axis=1)

    @property
    def view_residual(self) -> np.ndarray:
        """(V,) median residual (px) over the view's triangulated keypoints with a detection; NaN where none."""
        return median_per_view(self.residuals)

    @property
    def mean_error(self) -> float:
        e = (self.triangulation.tri.reproj_error[0] if self.correction is None else self.correction.reproj_error)
        e = e[np.isfinite(e)]
        return float(e.mean()) if len(e) else float("nan")

    @property
    def mean_inliers(self) -> float:
        valid = np.all(np.isfinite(self.points3d), axis=-1)
        return float(self.inliers[:, valid].sum(0).mean()) if valid.any() else 0.0


def load_frame(store, cand: CandidateInfo, cap: LoadedCapture, sigma: float = 4.0) -> FrameData:
    """FrameData for a claimed candidate; `sigma` the round's inlier threshold."""
    rec = store.get_triangulations(cand.round_index, ids=[int(cand.triangulation_id)])
    if len(rec) != 1:
        raise LookupError(f"candidate {cand.id}: its triangulation {cand.triangulation_id} is not in round "
                          f"{cand.round_index}")
    pts = rec.tri.points3d[0]
    proj = cap.rig.project(pts)  # NaN joints project to NaN
    row = cap.frame_row[int(cand.frame_id)]
    return FrameData(cand, rec, proj, crop_boxes(proj, cap.sizes), cap.paths[row], cap.names, sigma=float(sigma))


@dataclass
class RenderedFrame:
    html: str
    tiles: list[bytes | None]
    ms: dict[str, float] = field(default_factory=dict)


class FrameRenderer:
    """Crops, draws and encodes the tiles of a frame; caches decoded images and raw crops; prefetches."""

    def __init__(self, image_cache: ImageCache | None = None, tile: int = TILE, quality: int = 80,
                 max_crops: int = 64, decode_threads: int = 2):
        self.images = image_cache or ImageCache()
        self.tile = int(tile)
        self.quality = int(quality)
        self._crops: OrderedDict[int, list[np.ndarray | None]] = OrderedDict()
        self._max_crops = int(max_crops)
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mvboot-prefetch")
        self._decode_pool = ThreadPoolExecutor(max_workers=decode_threads, thread_name_prefix="mvboot-decode")
        self._pending: dict[int, threading.Event] = {}  # triangulation ids the prefetch is drawing
        self._rendered: OrderedDict[tuple[int, bool], RenderedFrame] = OrderedDict()

    def raw_crops(self, fr: FrameData) -> list[np.ndarray | None]:
        """Undrawn tiles (V,) of a frame, cached by triangulation id."""
        with self._lock:
            got = self._crops.get(fr.candidate.triangulation_id)
            if got is not None:
                self._crops.move_to_end(fr.candidate.triangulation_id)
                return got
        def one(v: int) -> np.ndarray | None:
            if not np.isfinite(fr.boxes[v, 0]):
                return None
            f = reduce_factor(fr.boxes[v, 2], self.tile)
            im = self.images.get(fr.paths[v], f)
            if im is None:
                return None
            box = fr.boxes[v].copy()
            if f > 1:  # box in the reduced image's pixels (pixel-centre convention)
                box[:2] = (box[:2] + 0.5) / f - 0.5
                box[2] /= f
            return cv2.warpAffine(im, tile_affine(box, self.tile), (self.tile, self.tile), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)

        out = list(self._decode_pool.map(one, range(fr.views)))  # cv2 releases the GIL while decoding
        with self._lock:
            self._crops[fr.candidate.triangulation_id] = out
            while len(self._crops) > self._max_crops:
                self._crops.popitem(last=False)
        return out

    def has(self, triangulation_id: int) -> bool:
        """Whether this triangulation's grid (without detections) is drawn or being drawn."""
        with self._lock:
            return (int(triangulation_id), False, 0) in self._rendered or int(triangulation_id) in self._pending

    def prefetch(self, frames: list[FrameData]) -> None:
        """Decode, crop, draw and encode these frames in the background (the next candidates of the queue), so the
        keypress only claims and sends."""
        for fr in frames:
            if not self.has(fr.candidate.triangulation_id):
                self._pool.submit(self.render, fr)

    def render(self, fr: FrameData, *, detections: bool = False, columns: int | None = None) -> RenderedFrame:
        """The frame's tiles and HTML grid; cached by (triangulation, detections shown). A grid another thread is
        drawing right now (the prefetch) is waited for, not drawn a second time (two renders would share the
        two cores)."""
        key = (fr.candidate.triangulation_id, bool(detections and fr.detections is not None), fr.revision)
        while True:
            with self._lock:
                got = self._rendered.get(key)
                if got is not None:
                    self._rendered.move_to_end(key)
                    return RenderedFrame(got.html, got.tiles, {"cached": 1.0, "total_ms": 0.0})
                busy = self._pending.get(fr.candidate.triangulation_id) if not (key[1] or key[2]) else None
                if busy is None:
                    mine = threading.Event()
                    if not (key[1] or key[2]):
                        self._pending[fr.candidate.triangulation_id] = mine
                    break
            if not busy.wait(timeout=10.0):
                mine = None
                break
        try:
            out = self._render(fr, detections=key[1], columns=columns)
            with self._lock:
                self._rendered[key] = out
                while len(self._rendered) > self._max_crops:
                    self._rendered.popitem(last=False)
            return out
        finally:
            if mine is not None:
                with self._lock:
                    if self._pending.get(fr.candidate.triangulation_id) is mine:
                        del self._pending[fr.candidate.triangulation_id]
                mine.set()

    def render_zoom(self, fr: FrameData, v: int, *, detections: bool = False, joint: int | None = None
                    ) -> bytes | None:
        """View `v` enlarged: its crop from the full-resolution image (at native scale, within ZOOM_MIN..ZOOM_MAX
        px), with thicker bones, outlined joint markers and, if asked, the raw detections; the joint being
        corrected ringed in white and the reviewer's clicks as white crosses. JPEG, or None."""
        if not np.isfinite(fr.boxes[v, 0]):
            return None
        im = self.images.get(fr.paths[v], 1)
        if im is None:
            return None
        M = zoom_affine(fr, v)
        size = zoom_side(fr, v)
        out = cv2.warpAffine(im, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=BACKGROUND)
        if detections and fr.detections is not None:
            draw_detections(out, to_tile(fr.detections[v].astype(np.float64), M), size=max(7, size // 60))
        draw_skeleton(out, to_tile(fr.proj[v], M), thickness=max(2, size // 240), radius=max(3, size // 120),
                      outline=True)
        if fr.correction is not None:
            clicked = np.flatnonzero(np.isfinite(fr.correction.clicks[v, :, 0]))
            for x, y in to_tile(fr.correction.clicks[v, clicked], M):
                cv2.drawMarker(out, (int(round(x)), int(round(y))), (255, 255, 255), cv2.MARKER_CROSS,
                               max(9, size // 40), 2)
        if joint is not None and np.isfinite(fr.proj[v, joint]).all():
            x, y = to_tile(fr.proj[v, joint][None], M)[0]
            cv2.circle(out, (int(round(x)), int(round(y))), max(8, size // 45), (255, 255, 255), 2, cv2.LINE_AA)
        return encode_jpeg(out, 90)

    def _render(self, fr: FrameData, *, detections: bool = False, columns: int | None = None) -> RenderedFrame:
        t0 = perf_counter()
        crops = self.raw_crops(fr)
        t1 = perf_counter()
        inl = fr.inlier_views
        res = fr.view_residual
        n_inl = fr.inliers.sum(axis=1)
        res_cls = residual_class(res, fr.sigma)
        tiles: list[bytes | None] = []
        thickness, radius = max(1, self.tile // 64), max(2, self.tile // 40)  # readable at the tile's size
        for v in range(fr.views):
            crop = crops[v]
            if crop is None:
                tiles.append(None)
                continue
            tile = crop.copy()
            M = tile_affine(fr.boxes[v], self.tile)
            if detections and fr.detections is not None:
                draw_detections(tile, to_tile(fr.detections[v].astype(np.float64), M), size=max(5, self.tile // 24))
            draw_skeleton(tile, to_tile(fr.proj[v], M), thickness=thickness, radius=radius, outline=True)
            col = INLIER_RGB if inl[v] else OUTLIER_RGB
            cv2.rectangle(tile, (1, 1), (self.tile - 2, self.tile - 2), col, 3)
            tiles.append(encode_jpeg(tile, self.quality))
        t2 = perf_counter()
        cols = columns or (4 if fr.views <= 12 else 5 if fr.views <= 20 else 6)
        cells = []

        def inl_txt(v: int) -> str:
            return f" · {int(n_inl[v])} inl" if cols <= 4 else ""

        for v in worst_first(res, [t is not None for t in tiles]):
            name = html.escape(fr.names[v])
            r = "–" if not np.isfinite(res[v]) else f"{res[v]:.1f} px"
            border = RESIDUAL_CSS[res_cls[v]]
            if tiles[v] is None:
                img = f'<div style="aspect-ratio:1;background:#202020;color:#888;font-size:10px;padding:4px">{name}' \
                      '<br>no view</div>'
            else:
                b64 = base64.b64encode(tiles[v]).decode("ascii")
                img = f'<img src="data:image/jpeg;base64,{b64}" style="width:100%;display:block" alt="{name}">'
            cells.append(f'<div class="mvb-tile" data-view="{v}" data-inlier="{int(inl[v])}" '
                         f'data-residual="{res_cls[v]}" style="min-width:0;border-bottom:3px solid {border};'
                         f'cursor:zoom-in" title="{name}: residual {r} (σ = {fr.sigma:g} px), {int(n_inl[v])} '
                         f'inlier keypoints; click to enlarge">{img}'
                         f'<div style="font:10px monospace;color:{border};background:#111;padding:1px 3px;'
                         f'white-space:nowrap;overflow:hidden">{name} · {r}{inl_txt(v)}</div></div>')
        body = (f'<div id="mvb-grid" data-candidate="{fr.candidate.id}" onclick="{_ZOOM_ONCLICK}" style="display:grid;'
                f'grid-template-columns:repeat({cols},minmax(0,1fr));gap:3px;background:#111;padding:3px">'
                + "".join(cells) + "</div>")
        t3 = perf_counter()
        return RenderedFrame(body, tiles, {"crop_ms": (t1 - t0) * 1e3, "draw_encode_ms": (t2 - t1) * 1e3,
                                           "html_ms": (t3 - t2) * 1e3, "total_ms": (t3 - t0) * 1e3})


CORRECTION_LABEL = "Correction click"  # the Verify text field a click on the enlarged view writes into


def _correction_onclick() -> str:
    """Inline JS for the enlarged image: while a joint is picked for correction (data-joint on #mvb-zoom), the
    click's pixel in the enlarged image goes to the CORRECTION_LABEL field as 'candidate:view:x:y:time'; else the
    click closes the view."""
    return ("(function(ev){const z=document.getElementById('mvb-zoom');if(!z)return;"
            "if(z.dataset.joint===''){" + _set_field_js("''") + "return;}"
            "const r=ev.target.getBoundingClientRect();const im=ev.target;"
            "const x=(ev.clientX-r.left)*im.naturalWidth/r.width-0.5;"
            "const y=(ev.clientY-r.top)*im.naturalHeight/r.height-0.5;"
            "const v=[z.dataset.candidate,z.dataset.view,x.toFixed(2),y.toFixed(2),Date.now()].join(':');"
            + _set_field_js("v", CORRECTION_LABEL) + "})(event)")


_CORRECTION_ONCLICK = _correction_onclick()
_SHOW_ONLOAD = "this.scrollIntoView({block:'nearest'})"  # an enlarged view opened from a tile low in the grid


def zoom_html(fr: FrameData, v: int, jpeg: bytes | None, joint: int | None = None) -> str:
    """The enlarged view `v` of a frame: a caption (name, residual coloured against σ, inliers) over the image. A
    click on the caption closes it; a click on the image places `joint` there (a correction), or closes it when no
    joint is picked."""
    name = html.escape(fr.names[v])
    res = fr.view_residual[v]
    cls = residual_class(np.array([res]), fr.sigma)[0]
    r = "–" if not np.isfinite(res) else f"{res:.1f} px"
    what = (f"click the image where <b>{html.escape(KEYPOINT_NAMES[joint])}</b> is (J / Shift+J: next / previous "
            "joint, V: next view)" if joint is not None else "click the image or V to go on; J to correct a joint")
    head = (f'<div class="mvb-zoom-caption" onclick="{_UNZOOM_ONCLICK}" style="font:12px monospace;color:#ddd;'
            f'padding:2px 4px;cursor:zoom-out">view {v}: {name} · residual '
            f'<span style="color:{RESIDUAL_CSS[cls]}">{r}</span> (σ = {fr.sigma:g} px) · '
            f'{int(fr.inliers[v].sum())} inlier keypoints · {what}</div>')
    cursor = "crosshair" if joint is not None else "zoom-out"
    img = ('<div style="color:#888;padding:8px">no image for this view</div>' if jpeg is None else
           f'<img src="data:image/jpeg;base64,{base64.b64encode(jpeg).decode("ascii")}" '
           f'onclick="{_CORRECTION_ONCLICK}" onload="{_SHOW_ONLOAD}" style="display:block;max-width:100%;'
           f'max-height:60vh;margin:auto;cursor:{cursor}" alt="{name}">')
    return (f'<div id="mvb-zoom" data-candidate="{fr.candidate.id}" data-view="{v}" data-residual="{cls}" '
            f'data-joint="{"" if joint is None else int(joint)}" data-revision="{fr.revision}" '
            f'style="border:2px solid {RESIDUAL_CSS[cls]};background:#111;margin-bottom:4px">{head}{img}</div>')


def naive_render(fr: FrameData, tile: int = TILE) -> list[bytes]:
    """Baseline for the benchmark: decode every full image, draw on it, resize, encode as PNG."""
    out = []
    for v in range(fr.views):
        im = read_rgb(fr.paths[v])
        if im is None or not np.isfinite(fr.boxes[v, 0]):
            continue
        draw_hand(im, fr.proj[v], radius=3, thickness=2)
        cx, cy, side = fr.boxes[v]
        x0, y0 = int(max(0, cx - side / 2)), int(max(0, cy - side / 2))
        crop = im[y0:int(cy + side / 2), x0:int(cx + side / 2)]
        if crop.size == 0:
            continue
        crop = cv2.resize(crop, (tile, tile))
        ok, buf = cv2.imencode(".png", crop[..., ::-1])
        out.append(buf.tobytes())
    return out
