"""Scene content: hand surfaces from keypoints, skin tones, forearm and sleeve, occluders, backgrounds,
lighting and sensor effects. All sampling takes a numpy Generator, so a seed fixes everything.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.synth.hand import HandShape
from core.synth.primitives import Lighting, Scene

_MIRROR = np.diag([1.0, -1.0, 1.0])

# sRGB skin albedos from very light to very dark (dorsal side).
_SKIN_SRGB = np.array([
    [241, 213, 193], [228, 185, 160], [214, 165, 132], [196, 140, 105],
    [168, 112, 78], [134, 86, 58], [100, 64, 44], [74, 48, 34],
], dtype=np.float64)
_PALM_SRGB = np.array([236, 186, 170], dtype=np.float64)
SKIN_TONE_RANGE = (0.0, float(len(_SKIN_SRGB) - 1))


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return (np.asarray(c, np.float64) / 255.0) ** 2.2


_GAMMA_LUT = (np.power(np.linspace(0, 1, 4096), 1 / 2.2) * 255.0).astype(np.float32)


def linear_to_srgb_u8(c: np.ndarray) -> np.ndarray:
    """Linear RGB (any shape) 0..1 -> sRGB 0..255 float32 (through a 4096-entry table)."""
    idx = (np.clip(c, 0.0, 1.0) * 4095.0 + 0.5).astype(np.int32)
    return _GAMMA_LUT[idx]


@dataclass
class Skin:
    dorsal: np.ndarray   # linear RGB
    palm: np.ndarray
    nail: np.ndarray

    @classmethod
    def sample(cls, rng: np.random.Generator, tone: tuple[float, float] = SKIN_TONE_RANGE) -> Skin:
        """`tone`: the range of palette positions drawn from (0 very light .. 7 very dark)."""
        x = rng.uniform(*tone)
        i = min(int(x), len(_SKIN_SRGB) - 2)
        f = x - i
        c = _SKIN_SRGB[i] * (1 - f) + _SKIN_SRGB[i + 1] * f
        c = c * (1 + rng.normal(0, 0.03, 3)) + rng.normal(0, 4)  # hue and brightness jitter
        mix = 0.25 + 0.25 * (x / (len(_SKIN_SRGB) - 1))          # darker skin: lighter palms
        palm = c * (1 - mix) + _PALM_SRGB * mix
        nail = c * 0.45 + np.array([235, 200, 195]) * 0.55
        return cls(srgb_to_linear(np.clip(c, 0, 255)), srgb_to_linear(np.clip(palm, 0, 255)),
                   srgb_to_linear(np.clip(nail, 0, 255)))


def random_color(rng: np.random.Generator, lo: float = 20, hi: float = 235) -> np.ndarray:
    return rng.uniform(lo, hi, 3)


def sample_sleeve(rng: np.random.Generator, rate: float, start: tuple[float, float], lo: float = 20,
                  hi: float = 235) -> tuple[float, np.ndarray] | None:
    """A sleeve (start cm from the wrist, linear RGB colour with sRGB channels in lo..hi) with probability
    `rate`, else None. Always draws the coin first, so the stream is the same whatever the rate."""
    if rng.random() >= rate:
        return None
    return float(rng.uniform(*start)), srgb_to_linear(random_color(rng, lo, hi))


# -- hands -----------------------------------------------------------------------------------------------
def hand_local_surface(shape: HandShape, joints: np.ndarray) -> tuple[list, list]:
    """Round cones [(pa, pb, ra, rb)] and ellipsoids [(centre, axes)] of a right hand in its local frame."""
    L = shape.length
    r = shape.radii
    th = shape.palm_thickness
    cones, ells = [], []
    for f in range(5):
        ch = [1 + 4 * f + k for k in range(4)]
        for k in range(3):
            a, b = joints[ch[k]], joints[ch[k + 1]]
            ra, rb = r[f, k], r[f, k + 1]
            if k == 2:  # the tip keypoint sits just inside the skin at the end of the finger
                d = b - a
                n = np.linalg.norm(d)
                b = b - d / max(n, 1e-9) * rb * 0.6
            cones.append((a, b, ra, rb))
    # Palm: a flattened slab, metacarpal cones that surface as knuckles near the MCPs, the hypothenar pad.
    P = float(np.linalg.norm(shape.mcp[1]))  # wrist -> middle MCP
    base_y = np.array([-0.075, -0.025, 0.03, 0.08]) * L
    for f in range(1, 5):
        base = np.array([0.2 * P, base_y[f - 1], 0.0])
        mcp = joints[1 + 4 * f]
        cones.append((base, mcp, th * 0.8, r[f, 0] * 1.06))
    ells.append((np.array([0.5 * P, 0.035 * L, 0.0]), np.diag([0.56 * P, 0.205 * L, th])))
    ells.append((np.array([0.42 * P, 0.13 * L, 0.012 * L]), np.diag([0.37 * P, 0.075 * L, th * 0.98])))
    # Thenar eminence along the thumb metacarpal, pushed towards the palm centre and the palm side.
    cmc, tmcp = joints[1], joints[2]
    d1 = tmcp - cmc
    ln = np.linalg.norm(d1)
    d1 = d1 / max(ln, 1e-9)
    inward = np.array([0.0, 1.0, 0.0]) - d1 * d1[1]
    inward /= np.linalg.norm(inward)
    n = np.cross(d1, inward)
    n = n if n[2] > 0 else -n
    centre = cmc + d1 * ln * 0.35 + inward * 0.04 * L + n * 0.01 * L
    ells.append((centre, np.stack([d1 * ln * 0.62, inward * 0.075 * L, n * th * 1.05], 1)))
    # Wrist: a slightly flattened bulge joining the palm to the forearm.
    ells.append((np.array([0.04 * L, 0.0, 0.0]), np.diag([0.1 * L, 0.14 * L, th * 1.05])))
    return cones, ells


def fingernails(shape: HandShape, joints: np.ndarray, palmar: np.ndarray) -> list:
    """Thin ellipsoids (centre, axes) on the back of each distal phalanx, in the local frame."""
    out = []
    for f in range(5):
        dip, tip = joints[3 + 4 * f], joints[4 + 4 * f]
        d = tip - dip
        ln = float(np.linalg.norm(d))
        d = d / max(ln, 1e-9)
        back = -palmar[4 + 4 * f]
        back = back - d * np.dot(back, d)
        back = back / max(float(np.linalg.norm(back)), 1e-9)
        side = np.cross(d, back)
        r = shape.radii[f, 3]
        centre = dip + d * ln * 0.62 + back * r * 0.72
        out.append((centre, np.stack([d * ln * 0.36, side * r * 0.78, back * r * 0.38], 1)))
    return out


def add_hand(scene: Scene, shape: HandShape, joints_local: np.ndarray, R: np.ndarray, W: np.ndarray,
             left: bool, skin: Skin, elbow: np.ndarray | None = None, sleeve: tuple | None = None,
             palmar: np.ndarray | None = None) -> None:
    """Add one hand (plus forearm) to the scene. `joints_local` is the right-hand local keypoints (21, 3);
    R (3, 3) and W (3,) place the hand frame in the world; left hands are mirrored through y.
    `palmar` (21, 3), from forward_kinematics, orients the fingernails (none without it)."""
    M = R @ _MIRROR if left else R
    scene.palm_axes.append(R[:, 2].copy())
    ax = len(scene.palm_axes) - 1
    mat = scene.materials.add(skin.dorsal, skin.palm, ax, spec=0.07, shininess=9.0)
    cones, ells = hand_local_surface(shape, joints_local)
    for a, b, ra, rb in cones:
        scene.cone(W + M @ a, W + M @ b, ra, rb, mat)
    for c, axes in ells:
        scene.ellipsoid(W + M @ c, M @ axes, mat)
    if palmar is not None:
        nail = scene.materials.add(skin.nail, skin.nail, -1, spec=0.3, shininess=30.0)
        for c, axes in fingernails(shape, joints_local, palmar):
            scene.ellipsoid(W + M @ c, M @ axes, nail)
    if elbow is None:
        return
    L = shape.length
    u = W - elbow
    length = np.linalg.norm(u)
    u /= length
    lat = R[:, 1] - u * np.dot(R[:, 1], u)
    lat /= np.linalg.norm(lat)
    arm = scene.materials.add(skin.dorsal, skin.dorsal, -1, spec=0.1, shininess=12.0)
    rw, re = 0.1 * L, 0.125 * L
    # Under a sleeve the skin stops a little after the sleeve starts; long cones are split in pieces so
    # their screen boxes stay tight.
    skin_end = length if sleeve is None else min(length, sleeve[0] + 1.5)
    pieces = max(1, int(np.ceil(skin_end / 9.0)))
    # An oval forearm: a central cone and two thinner ones to the sides (radius and ulna).
    for off, scale in ((0.0, 1.0), (-0.055, 0.75), (0.055, 0.75)):
        p0 = W - u * 0.06 * L + lat * off * L
        p1 = elbow + lat * off * L * 1.2
        for k in range(pieces):
            f0, f1 = k / pieces * skin_end / length, (k + 1) / pieces * skin_end / length
            scene.cone(p0 + (p1 - p0) * f0, p0 + (p1 - p0) * f1, (rw + (re - rw) * f0) * scale,
                       (rw + (re - rw) * f1) * scale, arm)
    if sleeve is not None and sleeve[0] < length:
        start, col = sleeve
        smat = scene.materials.add(col, col, -1, spec=0.04, shininess=6.0)
        frac = start / length
        pieces = max(1, int(np.ceil((length - start) / 9.0)))
        for k in range(pieces):
            f0 = frac + (1 - frac) * k / pieces
            f1 = frac + (1 - frac) * (k + 1) / pieces
            scene.cone(W - u * length * f0, W - u * length * f1, rw + (re - rw) * f0 + 0.5 + 0.4 * (f0 - frac),
                       rw + (re - rw) * f1 + 0.5 + 0.4 * (f1 - frac), smat)


# -- occluders -------------------------------------------------------------------------------------------
OCCLUDER_KINDS = ("ball", "cylinder", "box")


def sample_occluder(rng: np.random.Generator, L: float) -> dict:
    """An occluder description in the hand's local frame (held in or in front of the palm)."""
    kind = OCCLUDER_KINDS[int(rng.integers(len(OCCLUDER_KINDS)))]
    col = srgb_to_linear(random_color(rng))
    held = bool(rng.random() < 0.6)
    if held:
        centre = np.array([rng.uniform(0.25, 0.45) * L, rng.uniform(-0.1, 0.15) * L, rng.uniform(0.2, 0.35) * L])
    else:  # floating near the hand, on any side
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        centre = np.array([0.45 * L, 0, 0]) + d * rng.uniform(0.35, 0.6) * L
    q = rng.normal(size=(3, 3))
    Rl, _ = np.linalg.qr(q)
    if np.linalg.det(Rl) < 0:
        Rl[:, 0] *= -1
    size = rng.uniform(0.12, 0.25) * L
    return {"kind": kind, "color": col, "centre": centre, "R": Rl, "size": size,
            "aspect": rng.uniform(0.5, 1.6, 3)}


def add_occluder(scene: Scene, occ: dict, R: np.ndarray, W: np.ndarray) -> None:
    mat = scene.materials.add(occ["color"], occ["color"], -1, spec=0.35, shininess=40.0)
    c = W + R @ occ["centre"]
    Rw = R @ occ["R"]
    s = occ["size"]
    if occ["kind"] == "ball":
        scene.ellipsoid(c, np.eye(3) * s, mat)
    elif occ["kind"] == "cylinder":
        ax = Rw[:, 0] * s * 2.0 * occ["aspect"][0]
        scene.cone(c - ax, c + ax, s * 0.55, s * 0.55, mat)
    else:
        scene.box(c, Rw, s * occ["aspect"] * 0.8, mat)


# -- lighting, background, sensor ------------------------------------------------------------------------
def sample_lighting(rng: np.random.Generator, up: np.ndarray, key: tuple = (0.63, 0.95), fill: tuple = (0.22, 0.6),
                    ambient: tuple = (0.23, 0.42), wrap: tuple = (0.25, 0.5), exposure: float = 1.6,
                    tint: tuple = (1.0, 1.0, 1.0), tint_jitter: float = 0.04, key_min_up: float = 0.1) -> Lighting:
    """Key + fill + ambient with strengths uniform in the given ranges, scaled down to at most `exposure` in
    total; `tint` (RGB, jittered) colours the light. The defaults are the renderer's standard soft light."""
    def direction(min_up: float) -> np.ndarray:
        while True:
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            if np.dot(d, up) >= min_up:
                return d

    tint = np.asarray(tint, np.float64) * (1.0 + rng.normal(0, tint_jitter, 3))
    # Soft, studio-like light by default (a MediaPipe check preferred it to high contrast: docs/synth.md), with
    # an exposure cap so light skin does not clip.
    key_dir, fill_dir = direction(key_min_up), direction(-0.6)
    k, f, amb = float(rng.uniform(*key)), float(rng.uniform(*fill)), float(rng.uniform(*ambient))
    expo = min(1.0, exposure / (k + amb + 0.5 * f))
    return Lighting(key_dir=key_dir, fill_dir=fill_dir, key=k * expo, fill=f * expo, ambient=amb * expo,
                    wrap=float(rng.uniform(*wrap)), color=tint / tint.mean())


def make_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random RGB uint8 background: gradient, low- and high-frequency texture and clutter shapes."""
    w, h = int(width), int(height)
    c0, c1 = random_color(rng, 10, 240), random_color(rng, 10, 240)
    ang = rng.uniform(0, 2 * np.pi)
    gx = (np.float32(np.cos(ang) / max(w, 1)) * np.arange(w, dtype=np.float32))[None, :]
    gy = (np.float32(np.sin(ang) / max(h, 1)) * np.arange(h, dtype=np.float32))[:, None]
    g = gx + gy
    g = (g - g.min()) / max(float(g.max() - g.min()), 1e-6)
    c0, c1 = c0.astype(np.float32), c1.astype(np.float32)
    img = c0[None, None] + (c1 - c0)[None, None] * g[..., None]
    low = rng.standard_normal((h // 24 + 2, w // 24 + 2, 3), dtype=np.float32)
    img += cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC) * rng.uniform(3, 15)
    hi = rng.standard_normal((h // 2 + 1, w // 2 + 1, 1), dtype=np.float32)
    img += cv2.resize(hi, (w, h), interpolation=cv2.INTER_LINEAR)[..., None] * rng.uniform(0, 6)
    img = np.clip(img, 0, 255).astype(np.uint8)
    n = int(rng.integers(3, 14))
    scale = max(w, h)
    for _ in range(n):
        col = tuple(float(v) for v in random_color(rng, 0, 255))
        kind = int(rng.integers(4))
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        sz = int(rng.uniform(0.03, 0.3) * scale)
        thick = -1 if rng.random() < 0.6 else int(rng.integers(1, 6))
        if kind == 0:
            cv2.rectangle(img, (cx - sz, cy - sz // 2), (cx + sz, cy + sz // 2), col, thick)
        elif kind == 1:
            cv2.circle(img, (cx, cy), max(sz // 2, 1), col, thick)
        elif kind == 2:
            cv2.line(img, (cx, cy), (int(rng.integers(0, w)), int(rng.integers(0, h))), col,
                     int(rng.integers(1, 8)))
        else:
            pts = (np.array([cx, cy]) + rng.normal(0, sz / 2, (5, 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], col)
    sigma = rng.uniform(0.3, 2.0)
    return cv2.GaussianBlur(img, (0, 0), sigma)


@dataclass
class Sensor:
    """Per-camera sensor: gain, white balance, noise level and defocus blur."""

    gain: float
    wb: np.ndarray
    noise: float
    blur: float

    @classmethod
    def sample(cls, rng: np.random.Generator, gain: tuple = (0.85, 1.15), noise: tuple = (1.0, 5.0),
               blur: tuple = (0.0, 0.9)) -> Sensor:
        """Gain, noise std (8-bit levels) and blur sigma (px) uniform in the given ranges; white balance ±3 %."""
        return cls(gain=float(rng.uniform(*gain)), wb=1.0 + rng.normal(0, 0.03, 3),
                   noise=float(rng.uniform(*noise)), blur=float(rng.uniform(*blur)))


class CameraLook:
    """A camera's static background (gain and white balance applied, pre-blurred) and its sensor; `finish`
    pastes a rendered hand region, blurs only around it, adds noise and returns the uint8 image."""

    def __init__(self, background: np.ndarray, sensor: Sensor):
        self.sensor = sensor
        self.scale = (sensor.gain * sensor.wb).astype(np.float32)
        self.bg = background.astype(np.float32) * self.scale[None, None]
        self.margin = int(np.ceil(3 * sensor.blur)) + 1 if sensor.blur > 0.25 else 0
        self.bg_blur = cv2.GaussianBlur(self.bg, (0, 0), sensor.blur) if self.margin else self.bg

    def finish(self, box, color: np.ndarray | None, alpha: np.ndarray | None, noise_pool: np.ndarray,
               rng: np.random.Generator) -> np.ndarray:
        h, w = self.bg.shape[:2]
        img = self.bg_blur.copy()
        if box is not None:
            x0, y0, x1, y1 = box
            m = self.margin
            wx0, wy0, wx1, wy1 = max(x0 - 2 * m, 0), max(y0 - 2 * m, 0), min(x1 + 2 * m, w), min(y1 + 2 * m, h)
            win = self.bg[wy0:wy1, wx0:wx1].copy()
            reg = win[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0]
            srgb = linear_to_srgb_u8(color) * self.scale[None, None]
            reg += (srgb - reg) * alpha[..., None]
            if m:
                win = cv2.GaussianBlur(win, (0, 0), self.sensor.blur)
                ix0, iy0, ix1, iy1 = max(x0 - m, 0), max(y0 - m, 0), min(x1 + m, w), min(y1 + m, h)
                img[iy0:iy1, ix0:ix1] = win[iy0 - wy0:iy1 - wy0, ix0 - wx0:ix1 - wx0]
            else:
                img[wy0:wy1, wx0:wx1] = win
        ph, pw = noise_pool.shape[:2]
        oy, ox = int(rng.integers(0, ph - h + 1)), int(rng.integers(0, pw - w + 1))
        noise = noise_pool[oy:oy + h, ox:ox + w]
        if not noise.flags.c_contiguous:
            noise = np.ascontiguousarray(noise)
        noisy = cv2.scaleAdd(noise, self.sensor.noise, img)
        return cv2.convertScaleAbs(cv2.max(noisy.reshape(h, -1), 0.0)).reshape(h, w, 3)


def encode_jpeg(img_rgb: np.ndarray, quality: int = 92) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def noise_pool(rng: np.random.Generator, width: int, height: int, rows: int = 32) -> np.ndarray:
    """Unit Gaussian noise (height + rows, width, 3): frames take it at random row offsets (no copy needed)."""
    return rng.standard_normal((height + rows, width, 3), dtype=np.float32)
