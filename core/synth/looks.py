"""Look variants: named appearance distributions for the synthetic renderer (docs/synth.md, "Looks").

A `Look` fixes where skin tone, sleeve, lighting, background and camera noise/blur are drawn from; the hand, its
pose, motion and cameras are not part of it. "default" is exactly the renderer's standard sampling (same draws,
same bytes); the other presets each move several of these so that a held-out test set can be rendered in an
appearance that never occurs in training (e.g. train on `all,-lab-noisy`, test on `lab-noisy`).

Looks are chosen by name: `parse_looks("studio,warm-indoor")`, `"all"` for every preset and `"-name"` to drop one
(`"all,-lab-noisy"`; a spec that starts with a drop starts from all).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from core.synth import backgrounds as bgs
from core.synth import scene as sc
from core.synth.primitives import Lighting

DEFAULT = "default"


@dataclass(frozen=True)
class Light:
    """A lighting family: strength ranges of key, fill and ambient, exposure cap, illuminant colour and a
    brightness factor (dim rooms) that, like the tint, also applies to the background."""

    key: tuple = (0.63, 0.95)
    fill: tuple = (0.22, 0.6)
    ambient: tuple = (0.23, 0.42)
    wrap: tuple = (0.25, 0.5)
    exposure: float = 1.6
    tint: tuple = (1.0, 1.0, 1.0)
    key_min_up: float = 0.1     # key light at least this far above the horizon (cosine with up)
    brightness: float = 1.0

    def illuminant(self) -> np.ndarray:
        """(3,) the background's sRGB colour factor: the hand's linear light factor (mean-normalised tint times
        brightness) through the display gamma, so hand and room darken and tint alike."""
        t = np.asarray(self.tint, np.float64)
        return (t / t.mean() * self.brightness) ** (1 / 2.2)


LIGHTS = {
    "default": Light(),
    # Big diffuse sources: strong ambient and fill, wide wrap, little modelling.
    "soft": Light(key=(0.35, 0.5), fill=(0.4, 0.55), ambient=(0.38, 0.5), wrap=(0.5, 0.65), exposure=1.1),
    # One bare lamp high up: the shaded side falls nearly black.
    "hard": Light(key=(1.05, 1.3), fill=(0.0, 0.08), ambient=(0.04, 0.1), wrap=(0.0, 0.12), key_min_up=0.4),
    # An evening room: everything (hand and background) at about half the light.
    "dim": Light(brightness=0.3),
    # Tungsten bulbs bounced off the walls: orange light on the hand and the room.
    "warm": Light(ambient=(0.3, 0.45), tint=(1.0, 0.8, 0.56), brightness=0.9),
}
# Palette positions of scene.Skin (0 very light .. 7 very dark).
SKIN_TONES = {"any": sc.SKIN_TONE_RANGE, "light": (0.0, 2.5), "medium": (2.5, 4.5), "dark": (4.5, 7.0)}
# sRGB channel range of the sleeve colour.
SLEEVE_COLORS = {"any": (20.0, 235.0), "dark": (15.0, 70.0), "light": (175.0, 240.0)}
BACKGROUNDS = {"default": sc.make_background, "plain": bgs.plain_background, "gradient": bgs.gradient_background,
               "cluttered": bgs.cluttered_background}


@dataclass(frozen=True)
class Look:
    """One appearance distribution. Ranges are (lo, hi) of uniform draws; names index the tables above."""

    name: str
    about: str = ""
    skin: str = "any"                       # SKIN_TONES
    sleeve: float | None = None             # sleeve probability; None: the writer's own (capture 0.7, singles 0.6)
    sleeve_color: str = "any"               # SLEEVE_COLORS
    light: str = "default"                  # LIGHTS
    background: str = "default"             # BACKGROUNDS
    noise: tuple = (1.0, 5.0)               # sensor noise std, 8-bit levels
    blur: tuple = (0.0, 0.9)                # defocus blur sigma, px
    gain: tuple = (0.85, 1.15)              # sensor gain

    def __post_init__(self):
        for key, table in (("skin", SKIN_TONES), ("sleeve_color", SLEEVE_COLORS), ("light", LIGHTS),
                           ("background", BACKGROUNDS)):
            value = getattr(self, key)
            if value not in table:
                raise ValueError(f"look {self.name!r}: unknown {key} {value!r} (known: {', '.join(table)})")

    # -- samplers: the default look makes exactly the draws of the renderer's standard sampling -------------
    def sample_skin(self, rng: np.random.Generator) -> sc.Skin:
        return sc.Skin.sample(rng, SKIN_TONES[self.skin])

    def sample_sleeve(self, rng: np.random.Generator, rate: float, start: tuple) -> tuple | None:
        """`rate` and `start` (cm from the wrist) are the writer's defaults; the look may override the rate."""
        lo, hi = SLEEVE_COLORS[self.sleeve_color]
        return sc.sample_sleeve(rng, rate if self.sleeve is None else self.sleeve, start, lo, hi)

    def sample_lighting(self, rng: np.random.Generator, up: np.ndarray) -> Lighting:
        spec = LIGHTS[self.light]
        light = sc.sample_lighting(rng, up, key=spec.key, fill=spec.fill, ambient=spec.ambient, wrap=spec.wrap,
                                   exposure=spec.exposure, tint=spec.tint, key_min_up=spec.key_min_up)
        if spec.brightness == 1.0:
            return light
        b = spec.brightness
        return replace(light, key=light.key * b, fill=light.fill * b, ambient=light.ambient * b)

    def make_background(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        """(height, width, 3) uint8, lit by the look's illuminant."""
        img = BACKGROUNDS[self.background](rng, width, height)
        ill = LIGHTS[self.light].illuminant()
        if np.allclose(ill, 1.0):
            return img
        return np.clip(img.astype(np.float32) * ill.astype(np.float32)[None, None], 0, 255).astype(np.uint8)

    def sample_sensor(self, rng: np.random.Generator) -> sc.Sensor:
        return sc.Sensor.sample(rng, gain=self.gain, noise=self.noise, blur=self.blur)


LOOKS: dict[str, Look] = {look.name: look for look in (
    Look(DEFAULT, "the renderer's standard sampling: any skin tone, random sleeve, soft random light, random "
                  "textured background with clutter shapes, noise 1-5, blur 0-0.9 px"),
    Look("studio", "plain backdrop, soft low-contrast light, clean sensor (noise 0.3-1.2, blur <= 0.3 px)",
         light="soft", background="plain", noise=(0.3, 1.2), blur=(0.0, 0.3)),
    Look("warm-indoor", "tungsten-orange light on hand and room, cluttered indoor background, medium skin, "
                        "noise 2-6", skin="medium", light="warm", background="cluttered", noise=(2.0, 6.0),
         blur=(0.2, 1.0)),
    Look("dark-skin-sleeve", "dark skin tones, always a light-coloured sleeve", skin="dark", sleeve=1.0,
         sleeve_color="light"),
    Look("lab-noisy", "hard directional lamp, painted-wall gradient, heavy sensor noise (6-12) and defocus "
                      "(1-1.8 px)", light="hard", background="gradient", noise=(6.0, 12.0), blur=(1.0, 1.8)),
    Look("dim", "half the light on hand and background, light skin, dark sleeves, noise 3-7", skin="light",
         sleeve_color="dark", light="dim", noise=(3.0, 7.0)),
)}


def known_looks() -> str:
    return ", ".join(LOOKS)


def parse_looks(spec: str | Iterable[str] | None) -> tuple[str, ...]:
    """Look names from a spec: None -> ("default",); "a,b" or ["a", "b"]; "all" = every preset; "-a" drops a
    (a spec starting with a drop starts from all). Order is kept, repeats are dropped. ValueError for unknown
    names or an empty result."""
    if spec is None:
        return (DEFAULT,)
    tokens = spec.split(",") if isinstance(spec, str) else [str(s) for s in spec]
    tokens = [t.strip() for t in tokens if t.strip()]
    names: list[str] = list(LOOKS) if tokens and tokens[0].startswith("-") else []
    for tok in tokens:
        drop = tok.startswith("-")
        name = tok[1:] if drop else tok
        group = list(LOOKS) if name == "all" else [name]
        for n in group:
            if n not in LOOKS:
                raise ValueError(f"unknown look {n!r} (known looks: {known_looks()}, all)")
            if drop:
                names = [x for x in names if x != n]
            elif n not in names:
                names.append(n)
    if not names:
        raise ValueError(f"look spec {spec!r} leaves no look (known looks: {known_looks()}, all)")
    return tuple(names)


def get_looks(spec: str | Iterable[str] | None) -> tuple[Look, ...]:
    return tuple(LOOKS[n] for n in parse_looks(spec))


def training_looks(exclude: str | Iterable[str], include_default: bool = True) -> tuple[str, ...]:
    """Every preset except `exclude` (a name or names), for a training set whose test look is held out."""
    drop = {exclude} if isinstance(exclude, str) else set(exclude)
    parse_looks(list(drop))  # unknown names raise
    return tuple(n for n in LOOKS if n not in drop and (include_default or n != DEFAULT))


def look_param(names: tuple[str, ...]) -> str | None:
    """The meta.json value of a look choice: None for the plain default (so its meta.json stays as before)."""
    return None if names == (DEFAULT,) else ",".join(names)


def pick(rng: np.random.Generator, n_looks: int, size: int | None = None):
    """Index of the look for each frame/item: uniform over the choice (no draw when there is only one)."""
    if n_looks == 1:
        return 0 if size is None else np.zeros(size, np.int64)
    return rng.integers(n_looks, size=size)
