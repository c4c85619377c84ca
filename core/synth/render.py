"""A depth-correct CPU ray caster for hands made of round cones, ellipsoids and boxes (numpy, no GPU).

Rays are cast in each camera's frame (origin 0) only through the screen region that the primitives cover;
each primitive is intersected only over its own projected bounding box. The nearest hit per pixel wins
(a z-buffer of ray distances), so self-occlusion and occluders are exact. Shading: wrapped Lambert for
two lights plus ambient, Blinn-Phong highlights, a palm/back skin tint and screen-space contact shading.

Lens distortion: the scene is rendered on an ideal pinhole "canvas" that covers the distorted image, then
remapped with cv2 through `Rig.undistort_pixels`, so the images follow core.camera's model exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from core.camera import Camera, Rig

_NEAR = 1.0  # cm: primitives nearer than this to a camera are not drawn


@dataclass
class Materials:
    """Per material: albedo (M, 3) and palm albedo (M, 3) in linear RGB 0..1, palm axis index (M,) into
    `Scene.palm_axes` (-1 none), specular strength (M,) and Blinn-Phong exponent (M,)."""

    albedo: list = field(default_factory=list)
    palm_albedo: list = field(default_factory=list)
    palm_axis: list = field(default_factory=list)
    spec: list = field(default_factory=list)
    shininess: list = field(default_factory=list)

    def add(self, albedo, palm_albedo=None, palm_axis=-1, spec=0.1, shininess=20.0) -> int:
        self.albedo.append(np.asarray(albedo, np.float64))
        self.palm_albedo.append(np.asarray(albedo if palm_albedo is None else palm_albedo, np.float64))
        self.palm_axis.append(int(palm_axis))
        self.spec.append(float(spec))
        self.shininess.append(float(shininess))
        return len(self.albedo) - 1


@dataclass
class Scene:
    """Primitives in world coordinates (cm)."""

    materials: Materials = field(default_factory=Materials)
    cones: list = field(default_factory=list)        # (pa, pb, ra, rb, mat)
    ellipsoids: list = field(default_factory=list)   # (centre, axes (3, 3) columns = semi-axis vectors, mat)
    boxes: list = field(default_factory=list)        # (centre, R (3, 3) columns = local axes, half (3,), mat)
    palm_axes: list = field(default_factory=list)    # world unit vectors (palm normals of the hands)

    def cone(self, pa, pb, ra, rb, mat) -> None:
        self.cones.append((np.asarray(pa, np.float64), np.asarray(pb, np.float64), float(ra), float(rb), mat))

    def ellipsoid(self, centre, axes, mat) -> None:
        self.ellipsoids.append((np.asarray(centre, np.float64), np.asarray(axes, np.float64), mat))

    def box(self, centre, R, half, mat) -> None:
        self.boxes.append((np.asarray(centre, np.float64), np.asarray(R, np.float64),
                           np.asarray(half, np.float64), mat))


@dataclass
class Lighting:
    key_dir: np.ndarray        # world unit vector from the scene towards the key light
    fill_dir: np.ndarray
    key: float = 0.85
    fill: float = 0.3
    ambient: float = 0.25
    wrap: float = 0.35         # wrapped diffuse, a cheap stand-in for subsurface scattering
    color: np.ndarray = field(default_factory=lambda: np.ones(3))


@dataclass
class ViewRender:
    """Result of rendering one view, in image pixels (after distortion): the region (x0, y0, x1, y1) that holds
    the hand, its colour (h, w, 3) float32 0..1 and coverage (h, w) float32, plus the canvas depth lookup."""

    box: tuple[int, int, int, int] | None
    color: np.ndarray | None
    alpha: np.ndarray | None


class _Canvas:
    """Ideal pinhole canvas for one camera: intrinsics, size and the remap from image pixels."""

    def __init__(self, cam: Camera):
        self.cam = cam
        w, h = cam.width, cam.height
        if not np.any(cam.dist):
            self.K = cam.K.copy()
            self.w, self.h = w, h
            self.map = None
            self.off = np.zeros(2)
            return
        rig = Rig([cam])
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        pix = np.stack([xs, ys], -1).reshape(1, -1, 2)
        ideal = rig.undistort_pixels(pix)[0]
        # Beyond the lens model's monotonic range the inversion fails: such pixels see no ray (background).
        back = rig.distort_pixels(ideal[None])[0]
        bad = ~np.all(np.isfinite(ideal), -1) | (np.linalg.norm(back - pix[0], axis=-1) > 0.05)
        ideal[bad] = np.nan
        ideal = ideal.reshape(h, w, 2)
        lo = np.floor(np.nanmin(ideal.reshape(-1, 2), axis=0)) - 2
        hi = np.ceil(np.nanmax(ideal.reshape(-1, 2), axis=0)) + 2
        # Keep the canvas at most 2x the image (strong distortion at the corners is cropped).
        lo = np.maximum(lo, [-w / 2, -h / 2])
        hi = np.minimum(hi, [1.5 * w, 1.5 * h])
        self.off = lo
        self.w, self.h = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
        self.K = cam.K.copy()
        self.K[0, 2] -= lo[0]
        self.K[1, 2] -= lo[1]
        self.map = np.nan_to_num(ideal - lo, nan=-1e6).astype(np.float32)  # (h, w, 2) canvas coords per pixel


def _bbox_of_spheres(c: np.ndarray, r: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Conservative pixel boxes (N, 4) x0, y0, x1, y1 (exclusive) of spheres (N, 3), (N,) in camera coords.

    Spheres that reach behind the near plane get the full canvas; spheres fully behind get an empty box."""
    cz = c[:, 2]
    front = cz - r > _NEAR
    zs = np.stack([np.maximum(cz - r, _NEAR), cz + r], -1)                      # (N, 2)
    xs = np.stack([c[:, 0] - r, c[:, 0] + r], -1)
    ys = np.stack([c[:, 1] - r, c[:, 1] + r], -1)
    qx = xs[:, :, None] / zs[:, None, :]
    qy = ys[:, :, None] / zs[:, None, :]
    u0 = K[0, 0] * qx.min(axis=(1, 2)) + K[0, 2]
    u1 = K[0, 0] * qx.max(axis=(1, 2)) + K[0, 2]
    v0 = K[1, 1] * qy.min(axis=(1, 2)) + K[1, 2]
    v1 = K[1, 1] * qy.max(axis=(1, 2)) + K[1, 2]
    box = np.stack([np.floor(u0), np.floor(v0), np.ceil(u1) + 1, np.ceil(v1) + 1], -1)
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, w)
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, h)
    box[~front & (cz + r > _NEAR)] = (0, 0, w, h)
    box[cz + r <= _NEAR] = (0, 0, 0, 0)
    return box.astype(np.int64)


class Renderer:
    """Renders `Scene`s through the cameras of a rig; keeps per-camera canvases (distortion maps)."""

    def __init__(self, rig: Rig, supersample: int = 1, cull: bool = True):
        self.rig = rig
        self.canvases = [_Canvas(c) for c in rig]
        self.ss = int(supersample)
        self.cull = bool(cull)  # False: test every primitive on every pixel (the benchmark's baseline)
        self.normal_blur = 1.2  # pixels

    # -- per view ----------------------------------------------------------------------------------------
    def render(self, scene: Scene, light: Lighting, view: int) -> tuple[ViewRender, _DepthLookup]:
        cv = self.canvases[view]
        cam = self.rig[view]
        R, t = cam.R, cam.t
        mats = scene.materials
        # Primitives in camera coordinates; bounding spheres for the screen boxes (a cone gets its two end
        # spheres: the cone lies in their convex hull, so the union of their boxes bounds its projection).
        nc, ne, nb = len(scene.cones), len(scene.ellipsoids), len(scene.boxes)
        if nc + ne + nb == 0:
            return ViewRender(None, None, None), _DepthLookup(None, cv)
        cen, rad = [np.zeros((0, 3))], [np.zeros(0)]
        if nc:
            PA = np.array([c[0] for c in scene.cones]) @ R.T + t
            PB = np.array([c[1] for c in scene.cones]) @ R.T + t
            RA = np.array([c[2] for c in scene.cones])
            RB = np.array([c[3] for c in scene.cones])
            CM = np.array([c[4] for c in scene.cones], np.int32)
            cen += [PA, PB]
            rad += [RA, RB]
        if ne:
            EC = np.array([e[0] for e in scene.ellipsoids]) @ R.T + t
            EA = np.einsum("ij,njk->nik", R, np.array([e[1] for e in scene.ellipsoids]))
            EM = np.array([e[2] for e in scene.ellipsoids], np.int32)
            cen.append(EC)
            rad.append(np.linalg.norm(EA, axis=1).max(axis=1))
        for c, _, half, _ in scene.boxes:
            cen.append((R @ c + t)[None])
            rad.append(np.array([np.linalg.norm(half)]))
        cen, rad = np.concatenate(cen), np.concatenate(rad)
        owner = np.r_[np.arange(nc), np.arange(nc), np.arange(nc, nc + ne + nb)].astype(np.int64)
        ss = self.ss
        K = cv.K.copy()
        if ss > 1:
            K[:2] *= ss
            K[0, 2] = (cv.K[0, 2] + 0.5) * ss - 0.5
            K[1, 2] = (cv.K[1, 2] + 0.5) * ss - 0.5
        W, H = cv.w * ss, cv.h * ss
        sb = _bbox_of_spheres(cen, rad, K, W, H)
        n_prim = nc + ne + nb
        big = np.iinfo(np.int64).max
        valid = (sb[:, 2] > sb[:, 0]) & (sb[:, 3] > sb[:, 1])
        boxes = np.zeros((n_prim, 4), np.int64)
        boxes[:, :2] = big
        np.minimum.at(boxes[:, 0], owner, np.where(valid, sb[:, 0], big))
        np.minimum.at(boxes[:, 1], owner, np.where(valid, sb[:, 1], big))
        np.maximum.at(boxes[:, 2], owner, np.where(valid, sb[:, 2], 0))
        np.maximum.at(boxes[:, 3], owner, np.where(valid, sb[:, 3], 0))
        # A cone reaching from in front of the camera to behind it: test the whole canvas.
        behind = cen[:, 2] + rad <= _NEAR
        mixed = np.zeros(n_prim, bool)
        np.logical_or.at(mixed, owner, behind)
        front = np.zeros(n_prim, bool)
        np.logical_or.at(front, owner, ~behind)
        boxes[mixed & front] = (0, 0, W, H)
        if not self.cull:
            boxes[front] = (0, 0, W, H)
        nonempty = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        if not nonempty.any():
            return ViewRender(None, None, None), _DepthLookup(None, cv)
        boxes[~nonempty] = 0
        rx0, ry0 = boxes[nonempty, 0].min(), boxes[nonempty, 1].min()
        rx1, ry1 = boxes[nonempty, 2].max(), boxes[nonempty, 3].max()
        rw, rh = int(rx1 - rx0), int(ry1 - ry0)
        rel = boxes - np.array([rx0, ry0, rx0, ry0])
        rel[~nonempty] = 0
        # Unit ray directions through the region's pixel centres (flat, row-major).
        xs = ((np.arange(rx0, rx1, dtype=np.float64) - K[0, 2]) / K[0, 0])
        ys = ((np.arange(ry0, ry1, dtype=np.float64) - K[1, 2]) / K[1, 1])
        inv = 1.0 / np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1.0)
        dx = (xs[None, :] * inv).astype(np.float32).ravel()
        dy = (ys[:, None] * inv).astype(np.float32).ravel()
        dz = inv.astype(np.float32).ravel()
        T = np.full(rh * rw, np.inf, np.float32)
        results = []
        if nc:
            prim, pix, cnt = _pairs(rel[:nc], rw)
            if pix.size:
                tc, aux = _cones_t(PA, PB, RA, RB, cnt, dx[pix], dy[pix], dz[pix])
                np.minimum.at(T, pix, tc)
                results.append(("c", prim, pix, tc, aux))
        if ne:
            prim, pix, cnt = _pairs(rel[nc:nc + ne], rw)
            if pix.size:
                Minv = np.linalg.inv(EA)
                te, aux = _ellipsoids_t(EC, Minv, cnt, dx[pix], dy[pix], dz[pix])
                np.minimum.at(T, pix, te)
                results.append(("e", prim, pix, te, aux))
        for k, (c, Rb, half, m) in enumerate(scene.boxes):
            prim, pix, _ = _pairs(rel[nc + ne + k:nc + ne + k + 1], rw)
            if pix.size:
                tb_, nrm = _box(R @ c + t, R @ Rb, half, dx[pix], dy[pix], dz[pix])
                np.minimum.at(T, pix, tb_)
                results.append(("b", np.full(pix.size, m, np.int32), pix, tb_, nrm))
        NX = np.zeros(rh * rw, np.float32)
        NY = np.zeros(rh * rw, np.float32)
        NZ = np.zeros(rh * rw, np.float32)
        MID = np.zeros(rh * rw, np.int32)
        for kind, prim, pix, tt, aux in results:
            win = np.isfinite(tt) & (tt == T[pix])
            if not win.any():
                continue
            p = pix[win]
            if kind == "c":
                nx, ny, nz = _cones_normal(PA, PB, RA, RB, prim[win], tt[win], dx[p], dy[p], dz[p],
                                           {k: v[win] for k, v in aux.items()})
                MID[p] = CM[prim[win]]
            elif kind == "e":
                nx, ny, nz = _ellipsoids_normal(EC, aux, prim[win], tt[win], dx[p], dy[p], dz[p])
                MID[p] = EM[prim[win]]
            else:
                nx, ny, nz = aux[0][win], aux[1][win], aux[2][win]
                MID[p] = prim[win]
            NX[p], NY[p], NZ[p] = nx, ny, nz
        T, NX, NY, NZ, MID = (a.reshape(rh, rw) for a in (T, NX, NY, NZ, MID))
        dx, dy, dz = dx.reshape(rh, rw), dy.reshape(rh, rw), dz.reshape(rh, rw)
        hit = np.isfinite(T)
        DX, DY, DZ = dx, dy, dz
        color = self._shade(T, hit, NX, NY, NZ, MID, DX, DY, DZ, mats, scene, light, R)
        alpha = hit.astype(np.float32)
        depth = np.where(hit, T * DZ, np.inf)
        if ss > 1:
            color = cv2.resize(color, (rw // ss, rh // ss), interpolation=cv2.INTER_AREA) if rw >= ss else color
            alpha = cv2.resize(alpha, (rw // ss, rh // ss), interpolation=cv2.INTER_AREA)
            depth = depth[ss // 2::ss, ss // 2::ss][: rh // ss, : rw // ss]
            rx0, ry0 = rx0 // ss, ry0 // ss
        else:
            # Soften the silhouette: average colour across the edge with the neighbourhood.
            alpha = _soft_edges(alpha)
        lookup = _DepthLookup((rx0, ry0, depth), cv)
        return self._to_image(cv, rx0, ry0, color, alpha), lookup

    def _shade(self, T, hit, NX, NY, NZ, MID, DX, DY, DZ, mats: Materials, scene: Scene, light: Lighting,
               R: np.ndarray) -> np.ndarray:
        f32 = np.float32
        alb = np.array(mats.albedo, f32)
        palb = np.array(mats.palm_albedo, f32)
        pax = np.array(mats.palm_axis, np.int64)
        spec = np.array(mats.spec, f32)
        shin = np.array(mats.shininess, f32)
        idx = np.flatnonzero(hit)
        out = np.zeros(T.shape + (3,), f32)
        if idx.size == 0:
            return out
        m = MID.ravel()[idx]
        # Normals: unit length, then smoothed across the screen so that the seams where primitives meet
        # blend (skin has no creases there); the blur is weighted by coverage so silhouettes keep their shape.
        # One 4-channel blur for normals and coverage; one 2-channel blur for the contact shading's depth.
        inv0 = 1.0 / (np.sqrt(NX * NX + NY * NY + NZ * NZ) + f32(1e-12))
        cover = hit.astype(f32)
        depth = np.where(hit, T * DZ, f32(0.0)).astype(f32)
        stack = cv2.merge([NX * inv0, NY * inv0, NZ * inv0, cover])
        blur = cv2.GaussianBlur(stack, (0, 0), self.normal_blur).reshape(-1, 4)[idx]
        wsum = blur[:, 3] + f32(1e-6)
        nx, ny, nz = blur[:, 0] / wsum, blur[:, 1] / wsum, blur[:, 2] / wsum
        dblur = cv2.GaussianBlur(cv2.merge([depth, cover]), (0, 0), 2.5).reshape(-1, 2)[idx]
        near = dblur[:, 0] / np.maximum(dblur[:, 1], f32(1e-3))
        dx, dy, dz = DX.ravel()[idx], DY.ravel()[idx], DZ.ravel()[idx]
        inv = 1.0 / (np.sqrt(nx * nx + ny * ny + nz * nz) + f32(1e-12))
        # Normals face the viewer.
        inv = np.where(nx * dx + ny * dy + nz * dz > 0, -inv, inv)
        nx, ny, nz = nx * inv, ny * inv, nz * inv
        base = alb[m]
        if len(scene.palm_axes):
            has = pax[m] >= 0
            if has.any():
                axes_cam = (np.array(scene.palm_axes) @ R.T).astype(f32)   # palm normals in the camera frame
                pa = axes_cam[np.maximum(pax[m], 0)]
                wgt = _clip01((nx * pa[:, 0] + ny * pa[:, 1] + nz * pa[:, 2]) * f32(1.6) + f32(0.15)) * has
                base = base + (palb[m] - base) * wgt[:, None]
        Lk = (R @ light.key_dir).astype(f32)
        Lf = (R @ light.fill_dir).astype(f32)
        w = f32(light.wrap)
        cosk = nx * Lk[0] + ny * Lk[1] + nz * Lk[2]
        dk = _clip01((cosk + w) / (1 + w))
        df = _clip01((nx * Lf[0] + ny * Lf[1] + nz * Lf[2] + w) / (1 + w))
        # Screen-space contact shading: darken pixels that lie behind their neighbourhood (creases, gaps).
        occl = _clip01((depth.ravel()[idx] - near - f32(0.3)) * f32(1 / 2.0))
        ao = 1 - f32(0.35) * occl
        diffuse = f32(light.ambient) * ao + f32(light.key) * dk * (f32(0.6) + f32(0.4) * ao) + f32(light.fill) * df * ao
        # Blinn-Phong highlight: half vector between the light and the viewer (-d).
        hx, hy, hz = Lk[0] - dx, Lk[1] - dy, Lk[2] - dz
        hn = np.sqrt(hx * hx + hy * hy + hz * hz) + f32(1e-6)
        cos_h = _clip01((nx * hx + ny * hy + nz * hz) / hn)
        sp = spec[m] * np.exp(shin[m] * np.log(np.maximum(cos_h, f32(1e-6)))) * (cosk > 0) * f32(light.key)
        col = base * (diffuse[:, None] * light.color.astype(f32)[None]) + sp[:, None]
        out.reshape(-1, 3)[idx] = col
        return out

    def _to_image(self, cv: _Canvas, rx0: int, ry0: int, color: np.ndarray, alpha: np.ndarray) -> ViewRender:
        h, w = alpha.shape
        W, H = cv.cam.width, cv.cam.height
        if cv.map is None:
            x0, y0 = max(rx0, 0), max(ry0, 0)
            x1, y1 = min(rx0 + w, W), min(ry0 + h, H)
            if x1 <= x0 or y1 <= y0:
                return ViewRender(None, None, None)
            c = color[y0 - ry0:y1 - ry0, x0 - rx0:x1 - rx0]
            a = alpha[y0 - ry0:y1 - ry0, x0 - rx0:x1 - rx0]
            return ViewRender((x0, y0, x1, y1), c, a)
        # Image pixels whose canvas position falls in the region: first on an 8-px subsample of the map with a
        # generous margin (the map is smooth), then exactly inside the window that found.
        st, pad = 8, 24.0
        cm = cv.map[::st, ::st]
        cx, cy = cm[..., 0], cm[..., 1]
        near = (cx >= rx0 - pad) & (cx <= rx0 + w + pad) & (cy >= ry0 - pad) & (cy <= ry0 + h + pad)
        rows, cols = np.flatnonzero(near.any(1)), np.flatnonzero(near.any(0))
        if rows.size == 0:
            return ViewRender(None, None, None)
        wy0, wy1 = max(rows[0] * st - st, 0), min(rows[-1] * st + 2 * st, H)
        wx0, wx1 = max(cols[0] * st - st, 0), min(cols[-1] * st + 2 * st, W)
        win = cv.map[wy0:wy1, wx0:wx1]
        mx, my = win[..., 0], win[..., 1]
        inside = (mx >= rx0 - 1) & (mx <= rx0 + w) & (my >= ry0 - 1) & (my <= ry0 + h)
        rows, cols = np.flatnonzero(inside.any(1)), np.flatnonzero(inside.any(0))
        if rows.size == 0:
            return ViewRender(None, None, None)
        y0, y1, x0, x1 = wy0 + rows[0], wy0 + rows[-1] + 1, wx0 + cols[0], wx0 + cols[-1] + 1
        sub = cv.map[y0:y1, x0:x1]
        sx = sub[..., 0] - np.float32(rx0)
        sy = sub[..., 1] - np.float32(ry0)
        rgba = np.concatenate([color, alpha[..., None]], -1)
        out = cv2.remap(rgba, sx, sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return ViewRender((int(x0), int(y0), int(x1), int(y1)), out[..., :3], out[..., 3])


class _DepthLookup:
    """Nearest-surface depth at canvas pixels, for the visibility test."""

    def __init__(self, data, cv: _Canvas):
        self.data = data
        self.cv = cv

    def surface_depth(self, points_cam: np.ndarray) -> np.ndarray:
        """Depth (P,) of the first surface along the ray to each camera-frame point (P, 3); inf where none."""
        out = np.full(len(points_cam), np.inf)
        if self.data is None:
            return out
        x0, y0, depth = self.data
        z = points_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.cv.K[0, 0] * points_cam[:, 0] / z + self.cv.K[0, 2]
            v = self.cv.K[1, 1] * points_cam[:, 1] / z + self.cv.K[1, 2]
        ok = (z > 0) & np.isfinite(u) & np.isfinite(v)
        iu = np.zeros(len(z), np.int64)
        iv = np.zeros(len(z), np.int64)
        iu[ok] = np.round(u[ok]).astype(np.int64) - x0
        iv[ok] = np.round(v[ok]).astype(np.int64) - y0
        h, w = depth.shape
        ok &= (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        out[ok] = depth[iv[ok], iu[ok]]
        return out


def _clip01(x: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(x, 0.0, out=x), 1.0, out=x)


def _soft_edges(alpha: np.ndarray) -> np.ndarray:
    if alpha.size == 0:
        return alpha
    return cv2.GaussianBlur(alpha, (3, 3), 0.6)


# -- ray / primitive intersections (camera frame, rays from the origin, unit directions) ----------------
def _pairs(rel: np.ndarray, rw: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(primitive index, flat region pixel) for every pixel of every primitive's box (N, 4) x0 y0 x1 y1, and
    the pixel count per primitive (the pairs come sorted by primitive, so gathers can be np.repeat)."""
    w = np.maximum(rel[:, 2] - rel[:, 0], 0)
    h = np.maximum(rel[:, 3] - rel[:, 1], 0)
    n = w * h
    total = int(n.sum())
    prim = np.repeat(np.arange(len(rel)), n)
    if total == 0:
        return prim, prim, n
    start = np.cumsum(n) - n
    local = np.arange(total) - np.repeat(start, n)
    wr = np.repeat(w, n)
    ly, lx = np.divmod(local, wr)
    pix = (rel[prim, 1] + ly) * rw + rel[prim, 0] + lx
    return prim, pix, n


def _cones_t(PA, PB, RA, RB, counts, dx, dy, dz):
    """Ray hits with round cones (two spheres joined by their tangent cone), after I. Quilez, for pairs of
    (cone index, ray). Returns t (inf = miss) and what the normal needs."""
    ba = PB - PA
    oa = -PA
    rr = RA - RB
    m0 = np.sum(ba * ba, 1)
    m1 = np.sum(ba * oa, 1)
    m5 = np.sum(oa * oa, 1)
    m7 = np.sum(PB * PB, 1)
    d2 = m0 - rr * rr
    k0s = d2 * m5 - m1 * m1 + m1 * rr * RA * 2.0 - m0 * RA * RA
    f32 = np.float32
    # One gather of all per-cone constants: rows (P, 13) -> columns.
    table = np.stack([ba[:, 0], ba[:, 1], ba[:, 2], PA[:, 0], PA[:, 1], PA[:, 2], d2, m1, rr, RA, RB, k0s,
                      m5 - RA * RA, m7 - RB * RB], 0).astype(f32)
    bax, bay, baz, pax, pay, paz, d2p, m1p, rrp, rap, rbp, k0p, c1, c2 = np.repeat(table, counts, axis=1)
    m2 = bax * dx + bay * dy + baz * dz
    m3 = -(pax * dx + pay * dy + paz * dz)
    k2 = d2p - m2 * m2
    k1 = d2p * m3 - m1p * m2 + m2 * rrp * rap
    h = k1 * k1 - k0p * k2
    with np.errstate(invalid="ignore", divide="ignore"):
        tb = (-np.sqrt(h) - k1) / k2
        y = m1p - rap * rrp + tb * m2
        body = (h >= 0) & (y > 0) & (y < d2p) & (tb > 0)
        m6 = m3 - m2
        h1 = m3 * m3 - c1
        h2 = m6 * m6 - c2
        t1 = -m3 - np.sqrt(h1)
        t2 = -m6 - np.sqrt(h2)
    inf = f32(np.inf)
    t1 = np.where((h1 > 0) & (t1 > 0), t1, inf)
    t2 = np.where((h2 > 0) & (t2 > 0), t2, inf)
    use2 = t2 < t1
    t = np.where(body, tb, np.where(use2, t2, t1))
    return t, {"body": body, "use2": use2, "y": y}


def _cones_normal(PA, PB, RA, RB, prim, t, dx, dy, dz, aux):
    pa, pb = PA[prim].astype(np.float32), PB[prim].astype(np.float32)
    ba = pb - pa
    d2 = (np.sum((PB - PA) ** 2, 1) - (RA - RB) ** 2).astype(np.float32)[prim]
    px, py, pz = t * dx, t * dy, t * dz
    body, use2, y = aux["body"], aux["use2"], aux["y"]
    cx = np.where(use2, pb[:, 0], pa[:, 0])
    cy = np.where(use2, pb[:, 1], pa[:, 1])
    cz = np.where(use2, pb[:, 2], pa[:, 2])
    yy = np.where(body, y, 0.0)
    nx = np.where(body, d2 * (px - pa[:, 0]) - ba[:, 0] * yy, px - cx)
    ny = np.where(body, d2 * (py - pa[:, 1]) - ba[:, 1] * yy, py - cy)
    nz = np.where(body, d2 * (pz - pa[:, 2]) - ba[:, 2] * yy, pz - cz)
    return nx, ny, nz


def _ellipsoids_t(EC, Minv, counts, dx, dy, dz):
    o = -np.einsum("nij,nj->ni", Minv, EC)
    table = np.concatenate([Minv.reshape(-1, 9), o, (np.sum(o * o, 1) - 1.0)[:, None]], 1).T.astype(np.float32)
    m00, m01, m02, m10, m11, m12, m20, m21, m22, o0, o1, o2, cc = np.repeat(table, counts, axis=1)
    ddx = m00 * dx + m01 * dy + m02 * dz
    ddy = m10 * dx + m11 * dy + m12 * dz
    ddz = m20 * dx + m21 * dy + m22 * dz
    a = ddx * ddx + ddy * ddy + ddz * ddz
    b = o0 * ddx + o1 * ddy + o2 * ddz
    h = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(h)) / a
    t = np.where((h >= 0) & (t > 0), t, np.float32(np.inf))
    return t, Minv


def _ellipsoids_normal(EC, Minv, prim, t, dx, dy, dz):
    M = Minv[prim].astype(np.float32)
    q = np.stack([t * dx, t * dy, t * dz], -1) - EC[prim].astype(np.float32)
    loc = np.einsum("pij,pj->pi", M, q)
    n = np.einsum("pji,pj->pi", M, loc)                       # Minv^T (Minv (p - c))
    return n[:, 0], n[:, 1], n[:, 2]


def _box(c, Rc, half, dx, dy, dz):
    o = -(Rc.T @ c)
    ds = [Rc[0, k] * dx + Rc[1, k] * dy + Rc[2, k] * dz for k in range(3)]
    tn = np.full(dx.shape, -np.inf)
    tf = np.full(dx.shape, np.inf)
    axis = np.zeros(dx.shape, np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / ds[k]
            ta, tb = (-half[k] - o[k]) * inv, (half[k] - o[k]) * inv
            lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
            axis = np.where(lo > tn, k, axis)
            tn = np.maximum(tn, lo)
            tf = np.minimum(tf, hi)
    t = np.where((tn < tf) & (tn > 0), tn, np.inf).astype(np.float32)
    n = np.zeros(dx.shape + (3,))
    for k in range(3):
        s = -np.sign(ds[k]) * (axis == k)
        n += s[..., None] * Rc[:, k]
    n = n.astype(np.float32)
    return t, (n[:, 0], n[:, 1], n[:, 2])
