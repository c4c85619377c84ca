"""Viser playback of a `mvboot mocap` folder: the 3D hands (joints + bones) among the camera frustums, a timeline
slider with play/pause, and per-view reprojections (the images on the frustums and one larger view in the panel,
with the 3D hand projected and drawn with core.draw).

Everything is shown in metres (world units × unit_m). `Playback(server, directory)` builds the scene and GUI;
`set_frame(i)` is what the slider and the play thread call (thread-safe). `serve_playback(...)` blocks.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np

from core.camera import Camera, Rig
from core.draw import draw_hand
from core.formats.tracks import load_tracks_npz
from core.skeleton import BONES, bone_colors, keypoint_colors


def load_playback(directory: str | Path) -> dict:
    """Arrays of a mocap folder, with the rig rebuilt (raises ValueError when tracks.npz lacks it)."""
    d = Path(directory)
    path = d / "tracks.npz" if d.is_dir() else d
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no tracks.npz (run `mvboot mocap` first)")
    z = load_tracks_npz(path)
    data = dict(z)
    if "K" in z:
        names = [str(n) for n in z["camera_names"]]
        cams = [Camera(z["K"][v], z["R"][v], z["t"][v], z["dist"][v], int(z["sizes"][v][0]), int(z["sizes"][v][1]),
                       names[v]) for v in range(len(names))]
        data["rig"] = Rig(cams)
    else:
        data["rig"] = None
    return data


class Playback:
    """The playback scene and GUI on a viser server (shared by every client)."""

    def __init__(self, server, directory: str | Path, *, max_views: int = 8, thumb_width: int = 320):
        import viser.transforms as vtf

        self.server = server
        self.data = load_playback(directory)
        self.points = np.asarray(self.data["points"], np.float64)  # (F, H, 21, 3)
        self.raw = np.asarray(self.data.get("raw", self.points), np.float64)
        self.frames = np.asarray(self.data["frames"])
        self.hands = [str(h) for h in self.data["hands"]]
        self.unit_m = float(self.data.get("unit_m", 0.01))
        self.rig: Rig | None = self.data["rig"]
        self.fps = float(self.data.get("fps", 30.0))
        self.thumb_width = thumb_width
        self.lock = threading.RLock()  # setting the slider from here may call set_frame back
        self.current = -1
        self.playing = False
        F = len(self.frames)
        root = str(self.data.get("image_root", ""))
        paths = self.data.get("image_paths")
        self.paths = None if paths is None else [[(str(Path(root) / p) if p else None) for p in row] for row in paths]
        scene, gui = server.scene, server.gui
        scene.set_up_direction("-y" if self._y_down() else "+z")
        # cameras
        self.frustums = []
        self.views = []
        if self.rig is not None:
            V = len(self.rig)
            self.views = list(np.linspace(0, V - 1, min(max_views, V)).round().astype(int)) if max_views > 0 else []
            self.views = sorted(set(int(v) for v in self.views))
            for cam in self.rig:
                fov = 2 * np.arctan2(cam.height / 2, cam.K[1, 1])
                h = scene.add_camera_frustum(f"/cameras/{cam.name}", fov=float(fov), aspect=cam.width / cam.height,
                                             scale=0.15, color=(120, 120, 120), thickness=1.5,
                                             thickness_units="screen",
                                             wxyz=vtf.SO3.from_matrix(cam.R.T).wxyz,
                                             position=cam.center * self.unit_m)
                self.frustums.append(h)
        # hands
        self.joint_handles, self.bone_handles = [], []
        kc = keypoint_colors().astype(np.uint8)
        bc = bone_colors().astype(np.uint8)
        for hn in self.hands:
            self.joint_handles.append(scene.add_point_cloud(f"/hands/{hn}/joints", np.zeros((21, 3)), kc,
                                                            point_size=0.008, point_shape="circle",
                                                            precision="float32"))
            self.bone_handles.append(scene.add_line_segments(f"/hands/{hn}/bones", np.zeros((len(BONES), 2, 3)),
                                                             np.repeat(bc[:, None], 2, axis=1), thickness=3.0,
                                                             thickness_units="screen"))
        # GUI
        gui.add_markdown(f"**mocap** {len(self.frames)} frames, hands {', '.join(self.hands)}"
                         + (f", {len(self.rig)} views" if self.rig is not None else ""))
        self.slider = gui.add_slider("frame", min=0, max=max(F - 1, 0), step=1, initial_value=0)
        self.play_button = gui.add_button("Play / pause")
        self.speed = gui.add_number("fps", initial_value=round(self.fps, 2), min=0.5, max=240.0, step=0.5)
        self.show_raw = gui.add_checkbox("raw triangulation (no smoothing)", initial_value=False)
        self.info = gui.add_markdown("")
        self.view_pick = None
        self.view_image = None
        if self.rig is not None and self.paths is not None:
            self.view_pick = gui.add_dropdown("view", tuple(self.rig.names),
                                              initial_value=self.rig.names[self.views[0] if self.views else 0])
            self.view_image = gui.add_image(np.zeros((90, 160, 3), np.uint8), label="reprojection")
            self.view_pick.on_update(lambda _: self.set_frame(self.current, force=True))
        self.slider.on_update(lambda _: self.set_frame(int(self.slider.value)))
        self.show_raw.on_update(lambda _: self.set_frame(self.current, force=True))
        self.play_button.on_click(lambda _: self.toggle())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play_loop, daemon=True, name="mocap-playback")
        self._thread.start()
        if F:
            self.set_frame(0)

    def _y_down(self) -> bool:
        """Panoptic worlds have −y up (cameras' +y, i.e. down, points along world +y on average)."""
        if self.rig is None:
            return False
        down = self.rig.R[:, 1, :].mean(axis=0)  # camera +y (down) in world coordinates
        return bool(down[1] > 0.5 * np.linalg.norm(down))

    # -- frames ---------------------------------------------------------------------------------------------------
    def track(self, f: int) -> np.ndarray:
        return (self.raw if self.show_raw.value else self.points)[f]

    def set_frame(self, f: int, force: bool = False) -> None:
        F = len(self.frames)
        if not F:
            return
        f = int(np.clip(f, 0, F - 1))
        with self.lock:
            if f == self.current and not force:
                return
            self.current = f
            X = self.track(f)  # (H, 21, 3)
            b = np.array(BONES)
            with self.server.atomic():
                for h in range(len(self.hands)):
                    ok = np.isfinite(X[h]).all(-1)
                    pts = np.where(ok[:, None], X[h], np.nan) * self.unit_m
                    vis_pts = np.where(ok[:, None], pts, 1e6)  # hidden far away (point clouds need finite values)
                    self.joint_handles[h].points = vis_pts.astype(np.float32)
                    both = ok[b[:, 0]] & ok[b[:, 1]]
                    segs = np.stack([pts[b[:, 0]], pts[b[:, 1]]], axis=1)
                    segs = np.where(both[:, None, None], segs, 1e6)
                    self.bone_handles[h].points = segs.astype(np.float32)
                n_ok = int(np.isfinite(X).all(-1).sum())
                self.info.content = (f"frame **{int(self.frames[f])}** ({f + 1}/{F}) — {n_ok} joints"
                                     + (" (raw)" if self.show_raw.value else ""))
                if int(self.slider.value) != f:
                    self.slider.value = f
                if self.rig is not None and self.paths is not None:
                    for v in self.views:
                        im = self.reprojection(f, v, self.thumb_width)
                        if im is not None:
                            self.frustums[v].image = im
                    if self.view_pick is not None and self.view_image is not None:
                        v = self.rig.names.index(self.view_pick.value)
                        im = self.reprojection(f, v, 640)
                        if im is not None:
                            self.view_image.image = im

    def reprojection(self, f: int, v: int, width: int) -> np.ndarray | None:
        """View v's image at frame f (RGB, `width` px wide) with the 3D hands projected and drawn."""
        path = self.paths[f][v] if self.paths is not None else None
        im = cv2.imread(path, cv2.IMREAD_COLOR) if path and Path(path).is_file() else None
        cam = self.rig[v]
        if im is None:
            im = np.full((cam.height, cam.width, 3), 40, np.uint8)
        else:
            im = cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
        s = width / im.shape[1]
        small = cv2.resize(im, (width, max(1, round(im.shape[0] * s))), interpolation=cv2.INTER_AREA)
        X = self.track(f)
        for h in range(len(self.hands)):
            ok = np.isfinite(X[h]).all(-1)
            if not ok.any():
                continue
            uv = self.rig.project(np.where(ok[:, None], X[h], 0.0)[None])[0, v]  # (21, 2)
            uv = np.where(ok[:, None], (uv + 0.5) * s - 0.5, np.nan)
            draw_hand(small, uv, radius=2 if width < 400 else 3, thickness=1 if width < 400 else 2)
        return small

    # -- play -----------------------------------------------------------------------------------------------------
    def toggle(self) -> None:
        self.playing = not self.playing

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if self.playing and len(self.frames):
                t = time.perf_counter()
                self.set_frame((self.current + 1) % len(self.frames))
                dt = 1.0 / max(float(self.speed.value), 0.5)
                self._stop.wait(max(0.0, dt - (time.perf_counter() - t)))
            else:
                self._stop.wait(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


def serve_playback(directory: str | Path, *, host: str = "127.0.0.1", port: int = 8080, max_views: int = 8,
                   access=None) -> None:
    """access: app.ui.access.Access; None means the rule for `host` (a generated token beyond loopback)."""
    from app.ui.access import access_for, browser_host, start_viser, url_with_token

    if access is None:
        access = access_for(host)
    load_playback(directory)  # a missing or truncated tracks file: one clear error before any server starts
    server = start_viser(host, port, access)
    try:
        pb = Playback(server, directory, max_views=max_views)
    except BaseException:
        server.stop()
        raise
    url = url_with_token(f"http://{browser_host(host)}:{server.get_port()}/", access)
    print(f"playback of {directory} on {url}  (Ctrl+C to stop)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        pb.close()
        server.stop()
