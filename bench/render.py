"""Rendering speed of the synthetic hand generator (core/synth).

Prints images/s for (a) the ray caster alone and (b) the full capture pipeline (render, composite,
sensor noise/blur, JPEG write, ground truth), at 320x240 and at the capture default (480x360), on dome10
views of a moving hand. The baseline, run in the same process, is the same ray caster without screen-box
culling (every primitive tested on every pixel).

    .venv/bin/python bench/render.py [--frames 20] [--views 10]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.synth import scene as sc  # noqa: E402
from core.synth.capture import write_capture  # noqa: E402
from core.synth.hand import forward_kinematics  # noqa: E402
from core.synth.motion import make_sequence  # noqa: E402
from core.synth.primitives import Scene  # noqa: E402
from core.synth.render import Renderer  # noqa: E402
from core.synth.rigs import CENTER, DEFAULT_HEIGHT, DEFAULT_WIDTH, UP, make_rig  # noqa: E402


def scenes(frames: int, seed: int = 0) -> list[Scene]:
    rng = np.random.default_rng(seed)
    seq = make_sequence(rng, frames, 1, CENTER)
    skin = sc.Skin.sample(rng)
    out = []
    for f in range(frames):
        s = Scene()
        for tr in seq.hands:
            sc.add_hand(s, tr.shape, forward_kinematics(tr.shape, tr.angles[f]).joints, tr.R[f], tr.wrist[f],
                        tr.side == "left", skin, elbow=tr.elbow[f], sleeve=(12.0, np.array([0.1, 0.1, 0.3])))
        out.append(s)
    return out


def render_rate(width: int, height: int, frames: int, views: int, cull: bool = True) -> tuple[float, float]:
    """(images per wall-clock second, images per CPU second of this process)."""
    rig = make_rig("dome10", views=views, width=width, height=height, distortion="none")
    ren = Renderer(rig, cull=cull)
    light = sc.sample_lighting(np.random.default_rng(1), UP)
    ss = scenes(frames)
    t0, c0 = time.perf_counter(), time.process_time()
    for s in ss:
        for v in range(len(rig)):
            ren.render(s, light, v)
    n = frames * len(rig)
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def pipeline_rate(width: int, height: int, frames: int, views: int) -> tuple[float, float, float]:
    """(images per wall-clock second, images per CPU second, wall seconds) of a whole `write_capture`."""
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        write_capture(Path(tmp) / "c", rig="dome10", views=views, frames=frames, width=width, height=height)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        return frames * views / wall, frames * views / cpu, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--views", type=int, default=10)
    args = ap.parse_args()
    for w, h in ((320, 240), (DEFAULT_WIDTH, DEFAULT_HEIGHT)):
        base, base_cpu = render_rate(w, h, 2, args.views, cull=False)
        fast, fast_cpu = render_rate(w, h, max(args.frames // 3, 2), args.views)
        full, full_cpu, wall = pipeline_rate(w, h, args.frames, args.views)
        print(f"{w}x{h}: ray caster {fast:6.1f} images/s wall ({fast_cpu:6.1f} per CPU-s); baseline without culling "
              f"{base:5.1f} ({base_cpu:5.1f}); speed-up x{fast_cpu / base_cpu:.0f}")
        print(f"{w}x{h}: full capture (dome10, {args.frames} frames: setup, render, ground truth, JPEG, files) "
              f"{full:6.1f} images/s wall ({full_cpu:6.1f} per CPU-s), {wall:.1f} s")


if __name__ == "__main__":
    main()
