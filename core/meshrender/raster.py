"""Drawing a mesh into a view: faces projected with the camera model, back faces culled, the rest drawn far to near
(a painter's algorithm) as anti-aliased OpenCV polygons, each shaded by wrapped diffuse light from two lights, a
rim term and a little specular; the same polygons write each face's depth, for the ground truth's visibility. Then
the view's own background, colour cast, blur, noise and JPEG."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from core.camera import Camera

SUB = 4  # OpenCV's sub-pixel bits for polygon vertices


@dataclass(frozen=True)
class Lighting:
    """Two directional lights (world unit vectors, towards the light) with colours, and the ambient level."""

    key: np.ndarray
    key_rgb: np.ndarray
    fill: np.ndarray
    fill_rgb: np.ndarray
    ambient: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Lighting:
        def unit():
            v = rng.normal(size=3)
            return v / np.linalg.norm(v)

        warm = np.array([1.0, rng.uniform(0.85, 1.0), rng.uniform(0.7, 0.95)])
        cool = np.array([rng.uniform(0.7, 0.9), rng.uniform(0.8, 1.0), 1.0])
        return cls(unit(), warm * rng.uniform(0.7, 1.0), unit(), cool * rng.uniform(0.2, 0.45),
                   float(rng.uniform(0.12, 0.3)))


def shade(mesh: trimesh.Trimesh, eye: np.ndarray, light: Lighting) -> np.ndarray:
    """Linear RGB `(Nf, 3)` of each face seen from `eye (3,)`: wrapped diffuse (skin scatters light past the
    terminator), a rim where the surface turns away from the eye, a weak specular highlight."""
    n = mesh.face_normals
    c = mesh.triangles_center
    albedo = mesh.visual.vertex_colors[mesh.faces, :3].mean(axis=1) / 255.0
    view = eye[None] - c
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    out = light.ambient * albedo
    for d, rgb in ((light.key, light.key_rgb), (light.fill, light.fill_rgb)):
        wrap = np.clip((n @ d + 0.35) / 1.35, 0, None)
        h = d[None] + view
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        spec = np.clip(np.sum(n * h, axis=1), 0, None) ** 24
        out = out + albedo * wrap[:, None] * rgb[None] + 0.06 * spec[:, None] * rgb[None]
    rim = (1 - np.clip(np.sum(n * view, axis=1), 0, 1)) ** 3
    return out + 0.12 * rim[:, None] * albedo


def rasterise(mesh: trimesh.Trimesh, cam: Camera, colours: np.ndarray, background: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """(image (H, W, 3) float linear RGB, depth (H, W) float: the drawn surface's camera depth, inf where none)."""
    V = mesh.vertices
    uv = cam.project(V)  # (Nv, 2), lens distortion included
    z = (V @ cam.R.T + cam.t)[:, 2]
    F = mesh.faces
    tri = uv[F]  # (Nf, 3, 2)
    fz = z[F].mean(axis=1)
    ok = (z[F] > 1.0).all(axis=1) & np.isfinite(tri).all(axis=(1, 2))
    # back faces: the normal points away from the camera
    toward = cam.center[None] - mesh.triangles_center
    ok &= np.sum(mesh.face_normals * toward, axis=1) > 0
    h, w = background.shape[:2]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    ok &= (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < w) & (lo[:, 1] < h)
    img = background.copy()
    depth = np.full((h, w), np.inf, np.float32)
    order = np.flatnonzero(ok)[np.argsort(-fz[ok])]
    pts = np.round(tri * (1 << SUB)).astype(np.int32)
    for i in order:
        col = tuple(float(x) for x in colours[i])
        cv2.fillConvexPoly(img, pts[i], col, lineType=cv2.LINE_AA, shift=SUB)
        cv2.fillConvexPoly(depth, pts[i], float(fz[i]), lineType=cv2.LINE_8, shift=SUB)
    return img, depth


def background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A room-like backdrop (linear RGB float): a two-colour gradient, a few soft shapes and straight edges."""
    c0, c1 = rng.uniform(0.05, 0.6, 3), rng.uniform(0.05, 0.6, 3)
    a = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:h, 0:w]
    t = ((xx - w / 2) * np.cos(a) + (yy - h / 2) * np.sin(a)) / max(w, h) + 0.5
    img = (c0[None, None] * (1 - t[..., None]) + c1[None, None] * t[..., None]).astype(np.float32)
    for _ in range(int(rng.integers(3, 9))):
        col = tuple(float(x) for x in rng.uniform(0.02, 0.8, 3))
        if rng.random() < 0.5:
            cv2.ellipse(img, (int(rng.uniform(0, w)), int(rng.uniform(0, h))),
                        (int(rng.uniform(5, w / 3)), int(rng.uniform(5, h / 3))), float(rng.uniform(0, 180)), 0, 360,
                        col, -1, cv2.LINE_AA)
        else:
            p = rng.uniform(0, 1, 4) * [w, h, w, h]
            cv2.line(img, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), col, int(rng.integers(1, 12)),
                     cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.8, 3.0)))


@dataclass(frozen=True)
class Sensor:
    """A camera's colour cast (gains), exposure, blur (px), read noise and JPEG quality."""

    gains: np.ndarray
    exposure: float
    blur: float
    noise: float
    quality: int

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Sensor:
        return cls(rng.uniform(0.85, 1.15, 3), float(rng.uniform(0.8, 1.3)), float(rng.uniform(0.0, 1.1)),
                   float(rng.uniform(0.004, 0.02)), int(rng.integers(70, 95)))

    def finish(self, linear: np.ndarray, rng: np.random.Generator) -> bytes:
        """The JPEG bytes of a linear RGB render through this sensor (gamma 1/2.2)."""
        x = linear * self.gains[None, None] * self.exposure
        if self.blur > 0.3:
            x = cv2.GaussianBlur(x, (0, 0), self.blur)
        x = x + rng.normal(0, self.noise, x.shape).astype(np.float32)
        srgb = np.clip(np.clip(x, 0, None) ** (1 / 2.2), 0, 1)
        bgr = cv2.cvtColor((srgb * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()
