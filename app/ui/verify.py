"""The Verify view of one browser: the reviewer's claimed candidate as a grid of view crops (left panel) and a 3D
hand among the camera frustums (scene), with Accept / Reject / Skip / Undo and per-finger rejects.

Each verdict is committed (store.add_verdict returns after the commit) before the next frame is claimed and shown,
and names the state it was made on (`based_on`: the candidate's verdict head when it was shown): a verdict on a
frame that another tab or reviewer decided meanwhile is refused, the reviewer is told, and the next frame comes.
While a browser is connected, a background heartbeat renews the claim on the frame it shows every quarter lease.
"""

from __future__ import annotations

import threading
import time
import traceback

import numpy as np
import viser
import viser.transforms as tf

from app.ui.corrections import NO_JOINT, CorrectionEdits
from app.ui.frames import CORRECTION_LABEL, ZOOM_LABEL, FrameData, zoom_html
from app.ui.tiles import worst_first
from app.ui.verify_panel import (
    beside_panel_shift,
    finger_label,
    finger_legend_html,
    premarked_html,
    untriangulated_fingers,
)
from core.skeleton import (
    BONES,
    FINGER_NAMES,
    KEYPOINT_NAMES,
    bone_colors,
    keypoint_colors,
)
from db.store import LeaseError, RoundStatus, StaleVerdictError, StoreError

ROOT = "/verify"
READ_ONLY_NOTE = ("this process may not write the store, so it is served read-only: verdicts, corrections, labels "
                  "and training are off.")


def _fmt(x: float, nd: int = 1) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


class VerifyView(CorrectionEdits):
    def __init__(self, app, client: viser.ClientHandle, reviewer: str):
        self.app = app
        self.client = client
        self.reviewer = reviewer
        self.session = app.session(reviewer)
        self.lock = threading.Lock()
        self.frame: FrameData | None = None
        self.round = None
        self._camera_set = False
        self._scene_built_for: int | None = None
        self.last_ms: dict[str, float] = {}
        self._pushed_at = 0.0
        gui = client.gui
        self.header = gui.add_markdown("Loading…")
        self.progress_md = gui.add_markdown("")
        with gui.add_folder("Verdict") as self.verdict_folder:
            self.b_accept = gui.add_button("Accept (Y)", color="green", icon=viser.Icon.CHECK)
            self.b_reject = gui.add_button("Reject (N)", color="red", icon=viser.Icon.X)
            self.b_skip = gui.add_button("Skip (K)", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            self.b_undo = gui.add_button("Undo (U)", icon=viser.Icon.ARROW_BACK_UP)
        with gui.add_folder("Reject fingers (1–5)", expand_by_default=True) as self.finger_folder:
            # The drawn skeleton's colours, tied to each finger's key and checkbox.
            self.legend = gui.add_html(finger_legend_html())
            self.fingers = [gui.add_checkbox(finger_label(i), False) for i in range(len(FINGER_NAMES))]
            self.premarked_html = gui.add_html("")
            self.reason = gui.add_text("Reason", "")
        with gui.add_folder("Correct joints (J)", expand_by_default=True) as self.correct_folder:
            self.joint_dd = gui.add_dropdown("Joint to correct", [NO_JOINT, *KEYPOINT_NAMES], initial_value=NO_JOINT)
            self.correction_field = gui.add_text(CORRECTION_LABEL, "", hint="written by a click on the enlarged "
                                                 "view: the picked joint is there")
            self.correction_md = gui.add_markdown("")
            self.b_clear = gui.add_button("Clear corrections", icon=viser.Icon.ERASER)
        self.show_dets = gui.add_checkbox("Raw detections (R)", False)
        self.zoom_field = gui.add_text(ZOOM_LABEL, "", hint="a view's index or camera name: that view at full "
                                       "resolution (click a tile, or V for the next view)")
        self.info_md = gui.add_markdown("")
        self.b_accept.on_click(lambda _: self.verdict("accept"))
        self.b_reject.on_click(lambda _: self.verdict("reject"))
        self.b_skip.on_click(lambda _: self.verdict("skip"))
        self.b_undo.on_click(lambda _: self.undo())
        self.show_dets.on_update(lambda _: self.redraw())
        self.zoom_field.on_update(lambda _: self._zoom_from_field())
        self.joint_dd.on_update(lambda _: self._joint_from_dropdown())
        self.correction_field.on_update(lambda _: self._correction_from_field())
        self.b_clear.on_click(lambda _: self.clear_corrections())
        self.zoom_view: int | None = None
        self.joint: int | None = None  # the joint a click on the enlarged view places
        self.clicks: np.ndarray | None = None  # (V, 21, 2) the reviewer's clicks on the shown frame, NaN elsewhere
        self.n_clicks = 0
        self.premarked: dict[str, str] = {}  # the shown frame's fingers flagged by the checks: {name: reason}

        self.panel = gui.add_panel()
        with self.panel.add_tab("Views", viser.Icon.LAYOUT_GRID):
            self.zoom = gui.add_html("")
            self.grid = gui.add_html("<div>no frame</div>")
        self.panel.dock_left()
        self.panel.set_width(720)
        self.scene_root = client.scene.add_frame(ROOT, show_axes=False)
        self.frustums: list = []
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat_loop, name=f"mvboot-lease-{reviewer}", daemon=True)
        self._beat.start()

    # -- actions ----------------------------------------------------------------------------------------------------
    def toggle_finger(self, i: int) -> None:
        self.fingers[i].value = not self.fingers[i].value

    def toggle_detections(self) -> None:
        self.show_dets.value = not self.show_dets.value

    def verdict(self, decision: str) -> None:
        with self.lock:
            fr = self.frame
            if fr is None:
                return
            if self.app.read_only:
                if decision == "skip":
                    self._load_next()  # browsing: the next frame of the queue
                else:
                    self.client.add_notification("Read-only store", READ_ONLY_NOTE, color="yellow",
                                                 auto_close_seconds=5)
                return
            if time.time() - self._pushed_at < self.app.min_dwell_s:
                # a key repeat or a double press: the browser cannot have shown this frame yet
                self.client.add_notification("Ignored", "that key came before the frame was on screen",
                                             color="yellow", auto_close_seconds=2)
                return
            rnd = self.app.current_round()
            c = fr.candidate
            if rnd is None or rnd.index != c.round_index or rnd.status in (RoundStatus.TRAINING, RoundStatus.FINISHED):
                self._load_next()  # the round moved on (retrain in another browser): show where it stands
                return
            rejected = self._rejected_fingers()
            if decision == "reject" and rejected:
                rejected = {}  # the whole hand is rejected anyway
            secs = time.time() - self.session.shown_at
            fix = fr.correction if decision == "accept" and fr.correction is not None else None
            try:
                self.app.store.add_verdict(c.id, self.reviewer, decision, rejected_fingers=rejected or None,
                                           reason=self.reason.value or None, seconds=secs, based_on=c.verdict_id,
                                           correction=fix if fix is not None and fix.changed.any() else None)
            except (StaleVerdictError, LeaseError):
                self.client.add_notification("Verdict not stored", f"frame {c.frame_number} {self._why_gone(fr)}; "
                                             "your verdict was not stored. Showing the next frame.",
                                             color="red", auto_close_seconds=8)
            except StoreError as exc:
                self.client.add_notification("Not recorded", str(exc), color="red", auto_close_seconds=5)
                return
            else:
                self.session.verdict_times.append(time.time())
            self._load_next()

    def _rejected_fingers(self) -> dict[str, str]:
        """The fingers ticked now, with the reviewer's reason, else the checks' reason for a pre-marked one."""
        out = {}
        for i, cb in enumerate(self.fingers):
            if cb.value:
                name = FINGER_NAMES[i]
                pre = self.premarked.get(name)
                out[name] = self.reason.value or (f"checks: {pre}" if pre is not None else "")
        return out

    def _why_gone(self, fr: FrameData) -> str:
        """Why this browser's frame is no longer its to judge: who decided it meanwhile, or who holds it now."""
        cur = self.app.store.get_candidate(fr.candidate.id)
        if cur is None:
            return "is gone from the store"
        if cur.verdict_id != fr.candidate.verdict_id:
            hist = self.app.store.verdict_history(fr.candidate.id)
            last = hist[-1] if hist else None
            if last is None:
                return "had its verdict withdrawn meanwhile"
            who = "in another tab" if last.reviewer == self.reviewer else f"by {last.reviewer}"
            return f"was decided ({last.decision}) {who} meanwhile"
        if cur.lease_reviewer not in (None, self.reviewer):
            return f"is now claimed by {cur.lease_reviewer} (your claim lapsed)"
        return "is no longer claimed by you (your claim lapsed)"

    # -- lease heartbeat --------------------------------------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        interval = max(self.app.lease_seconds / 4.0, 0.05)
        while not self._stop.wait(interval):
            try:
                self.heartbeat()
            except Exception:  # noqa: BLE001 - a failed renewal must not end the heartbeat
                traceback.print_exc()

    def heartbeat(self) -> bool:
        """Renew the claim on the shown frame. When it is gone (expired and taken, or decided in another tab),
        tell the reviewer and show the next frame. False when the claim was lost."""
        with self.lock:
            fr = self.frame
            if fr is None or self._stop.is_set() or self.app.read_only:
                return True
            if self.app.store.renew_lease(fr.candidate.id, self.reviewer, self.app.lease_seconds):
                return True
            why = self._why_gone(fr)
            self._load_next()
            nxt = self.frame
            if nxt is not None and _same_state(nxt, fr):
                return True  # released by a closed tab of this reviewer and claimed again: nothing changed
            self.client.add_notification("Frame taken back", f"frame {fr.candidate.frame_number} {why}. Showing the "
                                         "next frame.", color="yellow", auto_close_seconds=8)
            return False

    def stop(self) -> None:
        """End the heartbeat (the browser disconnected); the caller then releases the claim."""
        self._stop.set()
        if self._beat.is_alive() and self._beat is not threading.current_thread():
            self._beat.join(timeout=10.0)

    # -- enlarged view ----------------------------------------------------------------------------------------------
    def enlarge(self, view: int | None) -> None:
        """Show `view` of the current frame at full resolution above the grid (None: close it)."""
        with self.lock:
            fr = self.frame
            self.zoom_view = view if fr is not None and view is not None and 0 <= view < fr.views else None
            self._show_zoom()

    def next_zoom(self) -> None:
        """Key V: enlarge the next view that has a crop, in the grid's order (worst residual first); after the last
        one, close."""
        with self.lock:
            fr = self.frame
            if fr is None:
                return
            have = [v for v in worst_first(fr.view_residual, list(np.isfinite(fr.boxes[:, 0])))
                    if np.isfinite(fr.boxes[v, 0])]
            at = have.index(self.zoom_view) if self.zoom_view in have else -1
            self.zoom_view = have[at + 1] if at + 1 < len(have) else None
            self._show_zoom()

    def _zoom_from_field(self) -> None:
        text = self.zoom_field.value.strip()
        fr = self.frame
        if fr is None:
            return
        if not text:
            view = None
        elif text.isdigit():
            view = int(text)
        else:
            hits = [v for v, n in enumerate(fr.names) if n == text] or \
                   [v for v, n in enumerate(fr.names) if text.lower() in n.lower()]
            view = hits[0] if len(hits) == 1 else -1
        if view is not None and not 0 <= view < fr.views:
            self.client.add_notification("No such view", f"{text!r}: give a view index 0–{fr.views - 1} or a "
                                         "camera name", color="yellow", auto_close_seconds=4)
            return
        if view != self.zoom_view:
            self.enlarge(view)

    def _show_zoom(self) -> None:
        fr, v = self.frame, self.zoom_view
        if fr is None or v is None:
            if self.zoom.content:
                self.zoom.content = ""
            if self.zoom_field.value:
                self.zoom_field.value = ""
            return
        jpeg = self.app.renderer.render_zoom(fr, v, detections=self.show_dets.value, joint=self.joint)
        self.zoom.content = zoom_html(fr, v, jpeg, joint=self.joint)
        if self.zoom_field.value != str(v):
            self.zoom_field.value = str(v)

    # -- pre-marked fingers -----------------------------------------------------------------------------------------
    def _set_fingers_for(self, fr: FrameData | None) -> None:
        """A new frame: tick the fingers the per-finger checks flagged (the reviewer confirms with accept or clears
        a box), clear the others and the reason, and mark the flagged ones as pre-marked."""
        self.premarked = {} if fr is None else {k: v for k, v in fr.flagged_fingers.items() if k in FINGER_NAMES}
        # only what changes is sent: every message costs the browser a re-render on the keypress path
        for i, cb in enumerate(self.fingers):
            name = FINGER_NAMES[i]
            if cb.value != (name in self.premarked):
                cb.value = name in self.premarked
            label = finger_label(i, name in self.premarked)
            if cb.label != label:
                cb.label = label
        if self.reason.value:
            self.reason.value = ""
        text = premarked_html(self.premarked)
        if self.premarked_html.content != text:
            self.premarked_html.content = text

    def undo(self) -> None:
        with self.lock:
            rnd = self.app.current_round()
            if rnd is None:
                return
            if self.app.read_only:
                self.client.add_notification("Read-only store", READ_ONLY_NOTE, color="yellow", auto_close_seconds=5)
                return
            if rnd.status in (RoundStatus.TRAINING, RoundStatus.FINISHED):
                self.client.add_notification("Round closed", f"round {rnd.index} is {rnd.status}: its labels are "
                                             "built, so its verdicts stay", auto_close_seconds=4)
                return
            u = self.app.store.undo_last_verdict(self.reviewer, rnd.index, lease_seconds=self.app.lease_seconds)
            if u is None:
                self.client.add_notification("Nothing to undo", "", auto_close_seconds=2)
                return
            if self.session.verdict_times:
                self.session.verdict_times.pop()
            self._load_next()

    def refresh(self) -> None:
        with self.lock:
            self._load_next()

    def redraw(self) -> None:
        with self.lock:
            if self.frame is not None:
                self._show(self.frame, reclaimed=False)

    # -- loading and showing ----------------------------------------------------------------------------------------
    def _load_next(self) -> None:
        """Claim the reviewer's next frame and show it (or say where the round stands)."""
        t0 = time.perf_counter()
        shown = self.frame
        fr = self._claim_next()
        t1 = time.perf_counter()
        if fr is None or shown is None or not _same_state(fr, shown):
            self._set_fingers_for(fr)  # a new frame (or a new state of it): the checks' marks, no enlarged view
            self.zoom_view = None
            self._reset_corrections(fr)
            self._show_zoom()
        elif shown.correction is not None:
            fr = fr.corrected(shown.correction, self.app.capture(fr.candidate.capture_id).rig, shown.revision)
        if fr is None:
            self.frame = None
            return
        self._show(fr, reclaimed=True, t_load=(t1 - t0) * 1e3)
        self.app.prefetch_after(fr.candidate.round_index, fr.candidate.id)

    def _controls(self, frame: bool, undo: bool = True) -> None:
        """The verdict buttons and finger boxes only while a frame is shown (Undo also after the queue is done,
        to take the last verdict back; not once the round trains or is finished, when the store refuses it)."""
        writable = not self.app.read_only
        for h in (self.b_accept, self.b_reject, self.finger_folder, self.correct_folder):
            h.visible = frame and writable
        self.b_skip.visible = frame
        self.b_undo.visible = (frame or undo) and writable

    def _claim_next(self) -> FrameData | None:
        """The next frame claimed for this reviewer, or None after showing why there is none."""
        fr = self._claim_or_why()
        if fr is None:
            rnd = self.round
            self._controls(False, undo=rnd is not None and rnd.status not in (RoundStatus.FINISHED,
                                                                              RoundStatus.TRAINING))
        return fr

    def _claim_or_why(self) -> FrameData | None:
        self.round = rnd = self.app.current_round()
        if rnd is None:
            self.header.content = "**No round yet.** Run `mvboot round start` (or `mvboot demo`)."
            self.grid.content = "<div id='mvb-grid' data-candidate='none'>no round</div>"
            return None
        if rnd.status in (RoundStatus.FINISHED, RoundStatus.TRAINING):
            what = "is training d_{i+1}" if rnd.status == RoundStatus.TRAINING else "is finished"
            self.header.content = (f"**Round {rnd.index} {what}**: new verdicts would not change its labels. "
                                   "Start the next round below.")
            self.grid.content = f"<div id='mvb-grid' data-candidate='none'>round {rnd.status}</div>"
            self._progress(rnd)
            return None
        if self.app.read_only:  # nothing can be claimed: browse the queue in rank order
            shown = self.frame.candidate.id if self.frame is not None else None
            cand = self.app.browse_candidate(rnd.index, shown)
        else:
            cand = self.app.store.next_candidate(rnd.index, self.reviewer, lease_seconds=self.app.lease_seconds)
        if cand is None or cand.triangulation_id is None:
            counts = self.app.queue_counts(rnd.index)
            self.header.content = (f"**Round {rnd.index}: queue done** ({counts['done']} of {counts['total']} "
                                   "reviewed). Retrain below, or wait for other reviewers.")
            self.grid.content = "<div id='mvb-grid' data-candidate='none'>queue done</div>"
            self._progress(rnd)
            return None
        return self.app.frame(cand)

    def _show(self, fr: FrameData, reclaimed: bool, t_load: float = 0.0) -> None:
        t0 = time.perf_counter()
        self._controls(True)
        if self.show_dets.value:
            fr.detections = self.app.detections(fr, self.round.model_in_id if self.round else None)
        out = self.app.renderer.render(fr, detections=self.show_dets.value)
        t1 = time.perf_counter()
        with self.client.atomic():  # the views first: the browser shows them before it redraws the 3D scene
            self.grid.content = out.html
            c = fr.candidate
            self.header.content = (("**Read-only store**: " + READ_ONLY_NOTE + " K: next frame.  \n"
                                    if self.app.read_only else "") +
                                   f"**Round {c.round_index} · frame {c.frame_number}** · rank {c.rank + 1} · "
                                   f"candidate #{c.id}  \nscore {fr.triangulation.scores[0]:.1f} · "
                                   f"{int(fr.inlier_views.sum())}/{fr.views} inlier views · mean inliers "
                                   f"{fr.mean_inliers:.1f} · mean error {_fmt(fr.mean_error, 2)} px")
        with self.client.atomic():
            self._update_scene(fr)
            failed = [f"{k}: {v.get('reason')}" for k, v in fr.filters.items()
                      if isinstance(v, dict) and not v.get("ok", True)]
            missing = untriangulated_fingers(fr.points3d)
            self.info_md.content = (("Filters: all passed" if not failed else "Filters failed: " + "; ".join(failed))
                                    + ("  \n**Not triangulated:** " + ", ".join(missing) if missing else ""))
            self._progress(self.round)
        t2 = time.perf_counter()
        self._pushed_at = time.time()
        self.frame = fr
        if self.zoom_view is not None and not reclaimed:
            self._show_zoom()  # a redraw (detections toggled): the enlarged view follows
        if reclaimed:
            self.session.shown_at = time.time()
        self.last_ms = {"load_ms": t_load, "render_ms": (t1 - t0) * 1e3, "push_ms": (t2 - t1) * 1e3,
                        "total_ms": t_load + (t2 - t0) * 1e3, **{f"render.{k}": v for k, v in out.ms.items()}}
        self.app.timings.append(self.last_ms)
        del self.app.timings[:-1000]

    def _progress(self, rnd) -> None:
        if rnd is None:
            return
        c = self.app.queue_counts(rnd.index)
        fpm = self.session.frames_per_minute()
        self.progress_md.content = (f"{c['done']} of {c['total']} reviewed · ✓ {c['accept']} accepted · "
                                    f"✗ {c['reject']} rejected · {c['skip']} skipped · "
                                    f"{_fmt(fpm)} frames/min · reviewer `{self.reviewer}`")

    # -- 3D ---------------------------------------------------------------------------------------------------------
    def _update_scene(self, fr: FrameData) -> None:
        cap = self.app.capture(fr.candidate.capture_id)
        scene = self.client.scene
        rig = cap.rig
        if self._scene_built_for != fr.candidate.capture_id:
            for h in self.frustums:
                h.remove()
            self.frustums = []
            centers = rig.centers
            spread = float(np.median(np.linalg.norm(centers - centers.mean(0), axis=1))) or 1.0
            for v, cam in enumerate(rig):
                fov = 2 * np.arctan2(cam.height / 2, cam.K[1, 1])
                wxyz = tf.SO3.from_matrix(cam.R.T).wxyz
                self.frustums.append(scene.add_camera_frustum(
                    f"{ROOT}/cams/{v:03d}", fov=float(fov), aspect=cam.width / cam.height, scale=0.05 * spread,
                    thickness=1.5, thickness_units="screen", color=(120, 120, 120), wxyz=wxyz, position=centers[v]))
            self._scene_built_for = fr.candidate.capture_id
            self._spread = spread
        inl = fr.inlier_views
        for v, h in enumerate(self.frustums):
            col = (40, 200, 70) if inl[v] else (150, 150, 150)
            if tuple(h.color) != col:
                h.color = col
        pts = fr.points3d
        ok = np.all(np.isfinite(pts), axis=1)
        segs = [(a, b) for a, b in BONES if ok[a] and ok[b]]
        bcol = bone_colors()
        if segs:
            seg_pts = np.array([[pts[a], pts[b]] for a, b in segs], dtype=np.float32)
            seg_col = np.array([[bcol[BONES.index(s)]] * 2 for s in segs], dtype=np.uint8)
            scene.add_line_segments(f"{ROOT}/bones", seg_pts, seg_col, thickness=3.0,
                                    thickness_units="screen")
        if ok.any():
            scene.add_point_cloud(f"{ROOT}/joints", pts[ok].astype(np.float32), keypoint_colors()[ok],
                                  point_size=0.005 * self._spread, point_shape="circle")
        if not self._camera_set and ok.any():
            c = pts[ok].mean(0)
            up = -rig.R[:, 1, :].mean(0)
            up = up / (np.linalg.norm(up) or 1.0)
            eye = c + 0.8 * (rig.centers[0] - c)
            shift = beside_panel_shift(eye, c, up, self.client.camera)
            self.client.camera.up_direction = up
            self.client.camera.position = eye + shift  # position first: viser moves look_at along with it
            self.client.camera.look_at = c + shift
            self._camera_set = True

    def set_visible(self, visible: bool) -> None:
        self.scene_root.visible = visible
        self.panel.visible = visible


def _same_state(a: FrameData, b: FrameData) -> bool:
    """Whether two frames show the same candidate in the same state (the same verdict head)."""
    return a.candidate.id == b.candidate.id and a.candidate.verdict_id == b.candidate.verdict_id
