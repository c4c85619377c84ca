"""The Annotate view of one browser: click the 21 keypoints of a hand on an image (T0 labels, source 'manual').

The image is a scene image; viser reports a click in the scene as a ray, so the pixel is the ray's intersection with
the image plane. Images are chosen from the store by id (never by a browser-sent path).

Every action (a click, a key, a button, a joint picked in the list, loading, saving) runs on one worker in the order
it arrived, so a click always sets the joint the panel named when it was made. Clicks are taken on viser's event loop
(an async callback with no await, so in arrival order) and queued there; the worker applies a burst of them together
and then sends only the markers (points and bones above the image), never the image again. In the browser, a small
script spaces the releases viser's throttled click sender sees (POINTER_SPACER_JS), so none is dropped.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import viser
from viser._messages import RunJavascriptMessage

from app.ui.annotate.edits import JointEdits
from app.ui.annotate.frame import FrameAnnotation
from app.ui.annotate.geometry import IMAGE_HEIGHT, ROOT, fit_distance, ray_to_pixel
from app.ui.annotate.markers import MarkerDrawing
from app.ui.annotate.pointer_js import POINTER_SPACER_JS
from app.ui.ordered_worker import OrderedWorker
from app.ui.reference_hand import ABSENT, PLACED, UNSET, reference_hand_svg
from core.skeleton import HANDS, KEYPOINT_NAMES, NUM_KEYPOINTS, hand_name, hand_slot

ALL_VIEWS = "Label every view of the frame"


class AnnotateView(JointEdits, MarkerDrawing, FrameAnnotation):
    def __init__(self, app, client: viser.ClientHandle, reviewer: str):
        self.app = app
        self.client = client
        self.reviewer = reviewer
        self.lock = threading.RLock()  # the label state; changed only on the worker
        self.worker = OrderedWorker(after_batch=self._show)
        self.image_id: int | None = None
        self.image: np.ndarray | None = None
        self.handle = None
        self.render_wh = (IMAGE_HEIGHT, IMAGE_HEIGHT)
        self._geometry: tuple | None = None  # (image id, wxyz, position, render_wh, (W, H)) of the shown image
        self._framed_aspect: float | None = None
        self._docked = False
        self._dock_started: tuple[float, float] | None = None  # (when, canvas aspect before) of a new dock
        self.points = np.full((NUM_KEYPOINTS, 2), np.nan)
        self.visible = np.ones(NUM_KEYPOINTS, bool)
        self.state = np.zeros(NUM_KEYPOINTS, np.int8)
        self.pointer: int | None = 0  # the joint the next click sets (None: every joint decided)
        self.history: list[tuple[int, np.ndarray, bool, int]] = []
        self.occluded_next = False
        self.frame_ctx = None  # a multiview frame being labelled in several views (app/ui/annotate/frame.py)
        self.proposed = np.zeros(NUM_KEYPOINTS, bool)  # joints of the shown view proposed from other views' clicks
        self.note = ""  # the outcome of the last save or load, shown under the status until the next change
        self._markers: dict[str, object] = {}  # the marker nodes of the shown image
        gui = client.gui
        # T0 is labelled on single images: their captures come first, so Annotate opens on T0
        caps = sorted(app.store.captures(), key=lambda c: (c.kind != "singles", c.id))
        opts = [f"{c.id}: {c.name}" for c in caps] or ["(no capture)"]
        self.capture_dd = gui.add_dropdown("Capture", opts, initial_value=opts[0])
        self.frame_txt = gui.add_text("Find: frame", "", hint="a frame number (empty: all)")
        self.camera_txt = gui.add_text("Find: camera", "", hint="part of a camera name (empty: all)")
        self.found_md = gui.add_markdown("")
        self.image_dd = gui.add_dropdown("Image", ["(none)"], initial_value="(none)")
        self.b_load = gui.add_button("Load image", icon=viser.Icon.PHOTO)
        self.b_next = gui.add_button("Next unlabelled image", icon=viser.Icon.PLAYER_TRACK_NEXT)
        self.hand_dd = gui.add_dropdown("Hand", ["right", "left"], initial_value="right")
        self.all_views = gui.add_checkbox(ALL_VIEWS, False, hint="on a frame of a multiview capture: a joint "
                                          "clicked in two views is proposed in every other view (V: next view)")
        self.ref_html = gui.add_html(reference_hand_svg("right", self.state, None))
        self.status = gui.add_markdown("Choose an image.")
        self.joint_dd = gui.add_dropdown("Joint to place", list(KEYPOINT_NAMES), initial_value=KEYPOINT_NAMES[0])
        self.b_occ = gui.add_button("Next click occluded (O)")
        self.b_absent = gui.add_button("Not visible, no position (X)")
        self.b_undo = gui.add_button("Undo click (U)", icon=viser.Icon.ARROW_BACK_UP)
        self.b_save = gui.add_button("Save label", color="green", icon=viser.Icon.DEVICE_FLOPPY)
        self.capture_dd.on_update(lambda _: self._fill_images())
        self.frame_txt.on_update(lambda _: self._fill_images())
        self.camera_txt.on_update(lambda _: self._fill_images())
        self.hand_dd.on_update(lambda _: self.worker.submit(lambda: None))  # redraw the reference hand
        self.all_views.on_update(lambda _: self._reload())
        self.joint_dd.on_update(lambda _: self._on_joint_picked())
        self.b_load.on_click(lambda _: self.load_selected())
        self.b_next.on_click(lambda _: self.next_image())
        self.b_occ.on_click(lambda _: self.mark_occluded())
        self.b_absent.on_click(lambda _: self.mark_absent())
        self.b_undo.on_click(lambda _: self.undo())
        self.b_save.on_click(lambda _: self.save())
        client.camera.on_update(self._on_camera)
        client.scene.on_click()(self._on_click)
        self.root = client.scene.add_frame(ROOT, show_axes=False, visible=False)
        self._options: dict[str, int] = {}
        self._fill_images()

    # -- running actions in order -----------------------------------------------------------------------------------
    def _run(self, fn, *args, timeout: float = 60.0):
        """Queue `fn` behind every earlier action and wait for it (run at once when already on the worker)."""
        if self.worker.on_worker():
            return fn(*args)
        return self.worker.submit(fn, *args).result(timeout)

    # -- choosing an image ------------------------------------------------------------------------------------------
    def _capture_id(self) -> int | None:
        try:
            return int(self.capture_dd.value.split(":")[0])
        except ValueError:
            return None

    def _fill_images(self) -> None:
        """The images matching the Find fields, unlabelled first (labelled ones are marked ✓)."""
        cid = self._capture_id()
        text = self.frame_txt.value.strip()
        frame = int(text) if text.isdigit() else None
        rows, total, labelled = (self.app.find_images(cid, frame=frame, camera=self.camera_txt.value.strip())
                                 if cid is not None else ([], 0, set()))
        self.found_md.content = (f"{total} image(s) match" + (f", the first {len(rows)} listed" if total > len(rows)
                                                              else "") + (" — frame must be a number" if text and
                                                                          frame is None else ""))
        self._options = {}
        for r in rows:
            label = (f"#{r.id} frame {r.frame_number} cam {r.camera_name}" if r.frame_number is not None
                     else f"#{r.id} {r.path.rsplit('/', 1)[-1]}")
            self._options[("✓ " if r.id in labelled else "") + label] = r.id
        opts = list(self._options) or ["(none)"]
        self.image_dd.options = opts
        self.image_dd.value = opts[0]

    def load_selected(self) -> None:
        iid = self._options.get(self.image_dd.value)
        if iid is not None:
            self.load(iid)

    def next_image(self) -> None:
        """The first unlabelled image that matches; where every one is labelled, say so and stay on this image."""
        self._fill_images()
        left = [k for k in self._options if not k.startswith("✓ ")]
        if not left:
            self._run(self._say, "Every image that matches is labelled: none is left to label (choose another "
                                 "capture, or change the Find fields).")
            return
        self.image_dd.value = left[0]
        self.load_selected()

    def open_first(self) -> None:
        """Entering Annotate with no image: the first capture (T0's singles first) with an unlabelled image, and
        that image; where every image is labelled, the first capture, saying so."""
        options = list(self.capture_dd.options)
        for opt in options:
            self.capture_dd.value = opt
            self._fill_images()
            if any(not k.startswith("✓ ") for k in self._options):
                self.next_image()
                return
        if options:
            self.capture_dd.value = options[0]
        self.next_image()

    def _reload(self) -> None:
        """The frame mode was switched: the shown image again, in the new mode (its clicks start over)."""
        if self.image_id is not None:
            self.frame_ctx = None
            self.load(self.image_id)

    def _say(self, note: str) -> None:
        with self.lock:
            self.note = note

    def load(self, image_id: int) -> None:
        """Show image `image_id` (looked up in the store) and reset the clicks; the pointer goes to the wrist."""
        self._run(self._load, int(image_id))

    def _load(self, image_id: int) -> None:
        rows = self.app.store.images(image_ids=[image_id])
        im = self.app.images.get(rows[0].path) if rows else None
        if im is None:
            self.note = f"Image #{image_id} " + ("cannot be read." if rows else "is not in the store.")
            return
        with self.lock:
            self.note = ""
            self.image_id, self.image = image_id, im
            self.frame_ctx = self._frame_context_for(rows[0]) if self.all_views.value else None
            hand = image_hand(rows[0].extra, self.app.store.labels_for_image(image_id))
            if hand is not None and self.hand_dd.value != hand:
                self.hand_dd.value = hand  # the image's own hand: a left-hand single is labelled as one
            self.points[:] = np.nan
            self.visible[:] = True
            self.state[:] = UNSET
            self.pointer = 0  # every image starts at the wrist
            self.history.clear()
            self.occluded_next = False
            self.proposed[:] = False
            if self.frame_ctx is not None:  # a view of a frame: its clicks and proposals so far
                if self.frame_ctx.labels is None:
                    self.frame_ctx.relabel()
                self._view_state()
                self.pointer = self._first_unset()
            H, W = im.shape[:2]
            self.render_wh = (IMAGE_HEIGHT * W / H, IMAGE_HEIGHT)
            self.handle = self.client.scene.add_image(f"{ROOT}/image", im, self.render_wh[0], self.render_wh[1],
                                                      format="jpeg", jpeg_quality=90)
            self._add_markers()
            self._geometry = (image_id, self.handle.wxyz, self.handle.position, self.render_wh, (W, H))
            self._frame_camera()

    # -- where the image sits ---------------------------------------------------------------------------------------
    def _frame_camera(self) -> None:
        """Aim this browser's camera so the image, centred, fills FILL of the free canvas along its binding side:
        images of one aspect get one on-screen size whatever their resolution."""
        cam = self.client.camera
        self._wait_for_dock(cam)
        fov = float(cam.fov or 1.3)
        aspect = cam.image_width / cam.image_height if cam.image_height else 1.6
        self._framed_aspect = aspect
        dist = fit_distance(self.render_wh, fov, aspect)
        cam.up_direction = (0.0, -1.0, 0.0)
        cam.position = (0.0, 0.0, -dist)  # position first, then look_at (viser moves look_at with position)
        cam.look_at = (0.0, 0.0, 0.0)

    def _wait_for_dock(self, cam, timeout_s: float = 3.0) -> None:
        """Right after the panel docked, wait (on the worker, so the status shows the image only once it is framed)
        until the browser reports the narrower canvas, or `timeout_s`."""
        if self._dock_started is None:
            return
        t0, before = self._dock_started
        self._dock_started = None
        while time.monotonic() < t0 + timeout_s:
            if cam.image_height and abs(cam.image_width / cam.image_height / before - 1.0) > 0.02:
                return
            time.sleep(0.05)

    async def _on_camera(self, cam) -> None:
        """The canvas changed shape (the panel docked, the window resized): frame the image again. Zoom and pan by
        the user keep the shape and are left alone."""
        if self.image is None or not self._docked or not cam.image_height or self._framed_aspect is None:
            return
        if abs(cam.image_width / cam.image_height / self._framed_aspect - 1.0) > 0.02:
            self._framed_aspect = cam.image_width / cam.image_height  # once per change, not once per report
            self.worker.submit(self._frame_camera)

    def set_visible(self, visible: bool) -> None:
        """Annotate docks the control panel to the right edge, so the canvas (and the image in it) never lies
        under it; leaving Annotate floats it back to viser's default top-right corner."""
        self.root.visible = visible
        if visible and not self._docked:
            cam = self.client.camera
            aspect = cam.image_width / cam.image_height if cam.image_height else 0.0
            self._dock_started = (time.monotonic(), aspect) if aspect else None
            self.client.gui._websock_interface.queue_message(RunJavascriptMessage(source=POINTER_SPACER_JS))
            self.client.gui.main_panel.dock_right()
            self._docked = True
        elif not visible and self._docked:
            self.client.gui.main_panel.float(x=-15, y=15)
            self._docked = False

    # -- clicks and keys --------------------------------------------------------------------------------------------
    async def _on_click(self, event) -> None:
        """A click anywhere in this browser's scene, on viser's event loop in arrival order: where its ray meets the
        image goes to the worker's queue (no await here). A scene-wide click, not the image node's own: in the
        browser test node clicks were lost more often (docs/ui.md, Annotate)."""
        geo = self._geometry
        if geo is None or not self._docked:
            return
        image_id, wxyz, position, render_wh, image_wh = geo
        px = ray_to_pixel(event.ray_origin, event.ray_direction, wxyz, position, render_wh, image_wh)
        if px is not None:
            self.worker.submit(self._place, image_id, px[0], px[1], None)

    def _on_joint_picked(self) -> None:
        """The joint list changed: from the browser (or a script), the next click sets that joint; the worker's own
        updates of the list match the pointer already and do nothing."""
        k = KEYPOINT_NAMES.index(self.joint_dd.value)
        if k != self.pointer:
            self.worker.submit(self._pick, k)

    def place(self, x: float, y: float, joint: int | None = None) -> None:
        """Set `joint` (default: the one the pointer names) at pixel (x, y); re-placing moves it."""
        self._run(self._place, self.image_id, x, y, joint)

    def mark_occluded(self) -> None:
        self._run(self._occluded)

    def mark_absent(self) -> None:
        self._run(self._absent)

    def undo(self) -> None:
        self._run(self._undo)

    # -- what the browser shows -------------------------------------------------------------------------------------
    def _show(self) -> None:
        """After a burst of actions: the markers, the joint list, the status and the reference hand."""
        with self.lock:
            if self.pointer is not None and self.joint_dd.value != KEYPOINT_NAMES[self.pointer]:
                self.joint_dd.value = KEYPOINT_NAMES[self.pointer]
            self.ref_html.content = reference_hand_svg(self.hand_dd.value, self.state, self.pointer, self.visible)
            if self.image is None:
                self.status.content = self.note or "Choose an image."
                return
            self._draw_markers()
            placed, absent = int((self.state == PLACED).sum()), int((self.state == ABSENT).sum())
            nxt = (f"next: **{KEYPOINT_NAMES[self.pointer]}**" if self.pointer is not None
                   else "all joints set: **Save**")
            occ = " (occluded)" if self.occluded_next else ""
            frame = f"  \n{self._frame_status()}" if self.frame_ctx is not None else ""
            self.status.content = (f"Image #{self.image_id}: {placed} placed, {absent} absent of {NUM_KEYPOINTS} · "
                                   f"{nxt}{occ}{frame}" + (f"  \n{self.note}" if self.note else ""))

    # -- saving -----------------------------------------------------------------------------------------------------
    def save(self) -> int | None:
        """Store the label once every joint is placed or marked not visible (after every earlier click)."""
        return self._run(self._save)

    def _save(self) -> int | None:
        """The outcome goes to the status line, not a notification: viser's notifications sit over the canvas's
        top-left corner, where the image is."""
        with self.lock:
            if self.app.read_only:
                self.note = "Not saved: the store is served read-only (this process may not write it)."
                return None
            if self.frame_ctx is not None:
                return self._frame_save()
            if self.image_id is None or not (self.state == PLACED).any():
                self.note = "Nothing to save: place some keypoints first."
                return None
            unset = [KEYPOINT_NAMES[k] for k in np.flatnonzero(self.state == UNSET)]
            if unset:  # a label never stores a joint nobody decided on: place it or mark it not visible (X)
                self.note = (f"Not saved: {len(unset)} joint(s) not set (next: **{unset[0]}**; place them, or press X "
                             "for a joint that is not visible).")
                return None
            placed = self.state == PLACED
            w = placed.astype(np.float32)  # a joint marked not visible (X): no position, weight 0
            kp = np.where(placed[:, None], self.points, np.nan).astype(np.float32)
            vis = (self.visible & placed)[None]
            hand = hand_slot(self.hand_dd.value)
            ids = self.app.store.add_labels([self.image_id], kp[None], w[None], vis, source="manual",
                                            created_by=self.reviewer, hands=self.hand_dd.value)
            # a single holds one hand: a label saved with the other hand replaces that one, never stands beside it
            other = [lb.id for lb in self.app.store.labels_for_image(self.image_id)
                     if lb.source == "manual" and lb.person == 0 and lb.hand != hand and lb.id != ids[0]]
            if other and "hand" in (self.app.store.images(image_ids=[self.image_id])[0].extra or {}):
                self.app.store.supersede_labels(other, f"replaced by label {ids[0]} ({self.hand_dd.value} hand)")
            self.note = f"Saved label #{ids[0]} for image #{self.image_id}."
        return ids[0]


def image_hand(extra: dict | None, labels) -> str | None:
    """The hand an image shows: a single's own ('hand' in its metadata), else that of its standing manual label,
    else None (keep the list as it is)."""
    hand = (extra or {}).get("hand")
    if hand in HANDS:
        return hand
    manual = [lb for lb in labels if lb.source == "manual"]
    return hand_name(manual[-1].hand) if manual and 0 <= manual[-1].hand < len(HANDS) else None
