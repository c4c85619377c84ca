"""What the ray caster draws: primitives (round cones, ellipsoids, boxes) in world coordinates, their
materials and the lighting."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
