import numpy as np
import pytest

from core.camera import Camera, Rig, intrinsics, look_at


def ring_rig(V: int, radius: float = 2.5, width: int = 1920, height: int = 1080, focal: float = 1400.0,
             distortion=(-0.1, 0.02, 0.001, -0.001, 0.0), seed: int = 0) -> Rig:
    """V cameras spread over a sphere band around the origin, like a capture dome."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(V):
        az = 2 * np.pi * i / V + rng.uniform(-0.1, 0.1)
        el = rng.uniform(-0.3, 0.7)
        eye = radius * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        R, t = look_at(eye, rng.normal(size=3) * 0.02)
        cams.append(Camera(intrinsics(focal, width, height), R, t, distortion, width, height, f"{i:02d}"))
    return Rig(cams)


@pytest.fixture
def rig10() -> Rig:
    return ring_rig(10)
