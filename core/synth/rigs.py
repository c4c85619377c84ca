"""Camera rig presets around a capture volume (world: centimetres, y pointing down like Panoptic)."""

from __future__ import annotations

import numpy as np

from core.camera import Camera, Rig, intrinsics, look_at

UP = np.array([0.0, -1.0, 0.0])          # Panoptic's world has y pointing down
CENTER = np.array([0.0, -110.0, 0.0])     # centre of the capture volume: hand height of a standing person
RIG_PRESETS = ("dome31", "dome10", "ring8", "stereo2")
DEFAULT_VIEWS = {"dome31": 31, "dome10": 10, "ring8": 8, "stereo2": 2}

DEFAULT_WIDTH, DEFAULT_HEIGHT = 480, 360
DEFAULT_FOCAL = 900.0       # px at 480 wide; scaled with the width when only the resolution is given
DEFAULT_DISTANCE = 110.0    # cm from the centre of the volume


def _fibonacci_cap(n: int, el_lo: float, el_hi: float) -> np.ndarray:
    """n unit directions spread evenly over the band of elevations [el_lo, el_hi] degrees (above = up)."""
    z_lo, z_hi = np.sin(np.radians(el_lo)), np.sin(np.radians(el_hi))
    i = np.arange(n) + 0.5
    s = z_lo + (z_hi - z_lo) * i / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    rr = np.sqrt(1 - s * s)
    return np.stack([rr * np.cos(phi), s, rr * np.sin(phi)], -1)  # (x, up, z) in a y-up frame


def parse_distortion(spec) -> np.ndarray | str:
    """'none' | 'mild' | five comma-separated floats k1,k2,p1,p2,k3 (fewer are zero-padded)."""
    if spec is None or (isinstance(spec, str) and spec in ("none", "0", "")):
        return np.zeros(5)
    if isinstance(spec, str) and spec == "mild":
        return "mild"
    try:
        vals = np.asarray([float(v) for v in str(spec).split(",")] if isinstance(spec, str) else spec, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"distortion {spec!r}: give up to 5 numbers k1,k2,p1,p2,k3, 'none' or 'mild'") from None
    if vals.size > 5 or not np.all(np.isfinite(vals)):
        raise ValueError(f"distortion {spec!r}: give up to 5 finite numbers k1,k2,p1,p2,k3, 'none' or 'mild'")
    return np.pad(vals, (0, 5 - vals.size))


def make_rig(preset: str = "dome31", views: int | None = None, width: int = DEFAULT_WIDTH,
             height: int = DEFAULT_HEIGHT, focal: float | None = None, distance: float = DEFAULT_DISTANCE,
             distortion="none", seed: int = 0, center: np.ndarray = CENTER) -> Rig:
    """A rig of inward-looking cameras named 00_00, 00_01, ... (Panoptic HD naming).

    dome31/dome10: a sphere cap from 20° below to 65° above the horizon of the centre (Panoptic's HD dome);
    ring8: a horizontal ring at 10° elevation; stereo2: two cameras 12 cm apart facing the volume.
    Cameras aim at the centre with a small seeded jitter (aim ±2 cm, distance ±8 %, roll ±3°).
    """
    if preset not in RIG_PRESETS:
        raise ValueError(f"unknown rig {preset!r}; choose one of {', '.join(RIG_PRESETS)}")
    n = DEFAULT_VIEWS[preset] if views is None else int(views)
    if n < 1 or n > 500:
        raise ValueError(f"rig {preset}: {n} views; need 1..500")
    if width < 16 or height < 16 or width > 8192 or height > 8192:
        raise ValueError(f"image size {width}x{height}: need 16..8192 pixels per side")
    f = DEFAULT_FOCAL * width / DEFAULT_WIDTH if focal is None else float(focal)
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"focal length {focal!r}: must be a positive number of pixels")
    if not np.isfinite(distance) or distance <= 0:
        raise ValueError(f"camera distance {distance!r}: must be positive (cm)")
    rng = np.random.default_rng([int(seed), 7])
    if preset.startswith("dome"):
        dirs = _fibonacci_cap(n, -20.0, 65.0)
    elif preset == "ring8":
        a = 2 * np.pi * np.arange(n) / n
        e = np.radians(10.0)
        dirs = np.stack([np.cos(e) * np.cos(a), np.full(n, np.sin(e)), np.cos(e) * np.sin(a)], -1)
    else:  # stereo2 and its variants: cameras side by side on a horizontal baseline
        base = 12.0
        xs = (np.arange(n) - (n - 1) / 2) * base
        dirs = np.stack([xs / distance, np.full(n, np.sin(np.radians(10.0))), np.ones(n)], -1)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dist_vals = parse_distortion(distortion)
    cams = []
    for i, d in enumerate(dirs):
        world_dir = np.array([d[0], -d[1], d[2]])  # y-up construction -> y-down world
        r = distance * (1.0 + rng.uniform(-0.08, 0.08))
        eye = center + world_dir * r
        aim = center + rng.uniform(-2.0, 2.0, 3)
        up = UP if abs(np.dot(world_dir, UP)) < 0.98 else np.array([0.0, 0.0, 1.0])
        R, t = look_at(eye, aim, up)
        roll = np.radians(rng.uniform(-3.0, 3.0))
        Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        R, t = Rz @ R, Rz @ t
        if isinstance(dist_vals, str):  # mild: small random barrel distortion like real HD lenses
            dist = np.array([rng.uniform(-0.12, 0.0), rng.uniform(-0.02, 0.06), rng.normal(0, 5e-4),
                             rng.normal(0, 5e-4), 0.0])
        else:
            dist = dist_vals
        K = intrinsics(f, width, height)
        cams.append(Camera(K, R, t, dist, width, height, name=f"00_{i:02d}"))
    rig = Rig(cams)
    rig.validate()
    return rig
