"""A depth-correct CPU ray caster for hands made of round cones, ellipsoids and boxes (numpy, no GPU).

Rays are cast in each camera's frame (origin 0) only through the screen region that the primitives cover;
each primitive is intersected only over its own projected bounding box. The nearest hit per pixel wins
(a z-buffer of ray distances), so self-occlusion and occluders are exact. Shading: wrapped Lambert for
two lights plus ambient, Blinn-Phong highlights, a palm/back skin tint and screen-space contact shading.

Lens distortion: the scene is rendered on an ideal pinhole "canvas" that covers the distorted image, then
remapped with cv2 through `Rig.undistort_pixels`, so the images follow core.camera's model exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.camera import Rig
from core.synth.canvas import NEAR, Canvas, DepthLookup, bbox_of_spheres
from core.synth.primitives import Lighting, Materials, Scene
from core.synth.raycast import box_hits, box_pixels, cones_normal, cones_t, ellipsoids_normal, ellipsoids_t


@dataclass
class ViewRender:
    """Result of rendering one view, in image pixels (after distortion): the region (x0, y0, x1, y1) that holds
    the hand, its colour (h, w, 3) float32 0..1 and coverage (h, w) float32, plus the canvas depth lookup."""

    box: tuple[int, int, int, int] | None
    color: np.ndarray | None
    alpha: np.ndarray | None

class Renderer:
    """Renders `Scene`s through the cameras of a rig; keeps per-camera canvases (distortion maps)."""

    def __init__(self, rig: Rig, supersample: int = 1, cull: bool = True):
        self.rig = rig
        self.canvases = [Canvas(c) for c in rig]
        self.ss = int(supersample)
        self.cull = bool(cull)  # False: test every primitive on every pixel (the benchmark's baseline)
        self.normal_blur = 1.2  # pixels

    # -- per view ----------------------------------------------------------------------------------------
    def render(self, scene: Scene, light: Lighting, view: int) -> tuple[ViewRender, DepthLookup]:
        cv = self.canvases[view]
        cam = self.rig[view]
        R, t = cam.R, cam.t
        mats = scene.materials
        # Primitives in camera coordinates; bounding spheres for the screen boxes (a cone gets its two end
        # spheres: the cone lies in their convex hull, so the union of their boxes bounds its projection).
        nc, ne, nb = len(scene.cones), len(scene.ellipsoids), len(scene.boxes)
        if nc + ne + nb == 0:
            return ViewRender(None, None, None), DepthLookup(None, cv)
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
        sb = bbox_of_spheres(cen, rad, K, W, H)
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
        behind = cen[:, 2] + rad <= NEAR
        mixed = np.zeros(n_prim, bool)
        np.logical_or.at(mixed, owner, behind)
        front = np.zeros(n_prim, bool)
        np.logical_or.at(front, owner, ~behind)
        boxes[mixed & front] = (0, 0, W, H)
        if not self.cull:
            boxes[front] = (0, 0, W, H)
        nonempty = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        if not nonempty.any():
            return ViewRender(None, None, None), DepthLookup(None, cv)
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
            prim, pix, cnt = box_pixels(rel[:nc], rw)
            if pix.size:
                tc, aux = cones_t(PA, PB, RA, RB, cnt, dx[pix], dy[pix], dz[pix])
                np.minimum.at(T, pix, tc)
                results.append(("c", prim, pix, tc, aux))
        if ne:
            prim, pix, cnt = box_pixels(rel[nc:nc + ne], rw)
            if pix.size:
                Minv = np.linalg.inv(EA)
                te, aux = ellipsoids_t(EC, Minv, cnt, dx[pix], dy[pix], dz[pix])
                np.minimum.at(T, pix, te)
                results.append(("e", prim, pix, te, aux))
        for k, (c, Rb, half, m) in enumerate(scene.boxes):
            prim, pix, _ = box_pixels(rel[nc + ne + k:nc + ne + k + 1], rw)
            if pix.size:
                tb_, nrm = box_hits(R @ c + t, R @ Rb, half, dx[pix], dy[pix], dz[pix])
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
                nx, ny, nz = cones_normal(PA, PB, RA, RB, prim[win], tt[win], dx[p], dy[p], dz[p],
                                           {k: v[win] for k, v in aux.items()})
                MID[p] = CM[prim[win]]
            elif kind == "e":
                nx, ny, nz = ellipsoids_normal(EC, aux, prim[win], tt[win], dx[p], dy[p], dz[p])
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
        lookup = DepthLookup((rx0, ry0, depth), cv)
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

    def _to_image(self, cv: Canvas, rx0: int, ry0: int, color: np.ndarray, alpha: np.ndarray) -> ViewRender:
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


def _clip01(x: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(x, 0.0, out=x), 1.0, out=x)


def _soft_edges(alpha: np.ndarray) -> np.ndarray:
    if alpha.size == 0:
        return alpha
    return cv2.GaussianBlur(alpha, (3, 3), 0.6)
