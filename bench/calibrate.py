"""Benchmark: rig calibration from ChArUco board videos against known cameras.

Per rig (ring of 5, dome10, dome31) it renders board footage (`core.synth.board`, 640×480 mp4, mild barrel
distortion, principal points a few px off centre), calibrates it with mvboot (detection + intrinsics + spanning
tree + bundle adjustment), runs the same bundle adjustment started from the true cameras on the same detected
corners (the noise floor), and, with `--aniposelib PYTHON`, aniposelib's `CameraGroup.calibrate_videos` on the same
videos in that interpreter (its own environment; it is never imported here). Errors are measured after the rigid
transform that best aligns each result's camera centres with the truth.

    OMP_NUM_THREADS=1 .venv/bin/python bench/calibrate.py --rigs ring5,dome10 --aniposelib /path/to/venv/bin/python
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.calib.charuco import BoardSpec, detect_sources, open_sources  # noqa: E402
from core.calib.evaluate import noise_floor, rig_errors  # noqa: E402
from core.calib.pipeline import calibrate  # noqa: E402
from core.camera import Camera, Rig, rodrigues_to_matrix  # noqa: E402
from core.formats.calibration import read_panoptic  # noqa: E402
from core.synth.board import read_board_truth, write_board_capture  # noqa: E402

RIGS = {"ring5": ("ring8", 5), "dome10": ("dome10", None), "dome31": ("dome31", None)}
MM_PER_UNIT = 10.0  # the synthetic world is in cm

# Runs inside the aniposelib interpreter: argv[1] is a JSON job; prints the cameras as JSON on the last line.
ANIPOSE_JOB = r"""
import json, sys, time
job = json.loads(sys.argv[1])
from aniposelib.boards import CharucoBoard
from aniposelib.cameras import CameraGroup
b = job["board"]
board = CharucoBoard(b["squares"][0], b["squares"][1], square_length=b["square_size"],
                     marker_length=b["marker_size"], marker_bits=int(b["dictionary"][5]),
                     dict_size=int(b["dictionary"].split("_")[-1]))
cgroup = CameraGroup.from_names(job["names"])
t0 = time.perf_counter()
error, rows = cgroup.calibrate_videos([[v] for v in job["videos"]], board, verbose=False)
seconds = time.perf_counter() - t0
print(json.dumps({"seconds": seconds, "error": float(error), "cameras": cgroup.get_dicts()}))
"""


def render(root: Path, rig: str, frames: int, seed: int) -> Path:
    out = root / rig
    if not (out / "board.json").is_file():
        preset, views = RIGS[rig]
        t0 = time.perf_counter()
        write_board_capture(out, rig=preset, views=views, frames=frames, seed=seed, width=640, height=480,
                            fmt="mp4")
        print(f"rendered {out} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


def run_mvboot(folder: Path, spec: BoardSpec, max_frames: int):
    t0 = time.perf_counter()
    det = detect_sources(open_sources([folder / "videos"]), spec, max_frames)
    t_det = time.perf_counter() - t0
    res = calibrate(det, spec)
    t_all = time.perf_counter() - t0
    return det, res.rig, reprojection_rms(res.rig, det, spec), t_det, t_all


def run_aniposelib(python: str, folder: Path, spec: BoardSpec, names: list[str]) -> tuple[Rig, float, float]:
    videos = [str(folder / "videos" / f"{n}.mp4") for n in names]
    job = json.dumps({"board": spec.to_dict(), "names": names, "videos": videos})
    proc = subprocess.run([python, "-c", ANIPOSE_JOB, job], capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"aniposelib failed: {proc.stderr.strip().splitlines()[-1:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    cams = [Camera(np.asarray(c["matrix"]), rodrigues_to_matrix(np.asarray(c["rotation"], float).ravel()),
                   np.asarray(c["translation"], float).ravel(), np.asarray(c["distortions"], float).ravel()[:5],
                   int(c["size"][0]), int(c["size"][1]), str(c["name"])) for c in out["cameras"]]
    return Rig(cams), float(out["seconds"]), float(out["error"])


def reprojection_rms(rig: Rig, det, spec: BoardSpec) -> float:
    """RMS px of all detected corners under `rig`, board poses refit per view by PnP: one measure for every
    method (views the rig fits worse than 2 px are left out)."""
    from core.calib.extrinsics import board_poses

    by_name = {c.name: c for c in rig}
    r = Rig([by_name[n] for n in det.names])
    obj = spec.object_points()
    Rb, tb, valid, rms = board_poses(det.corners, obj, r.K, r.dist)
    n = det.counts
    ok = valid & (n > 0)
    return float(np.sqrt(np.sum(rms[ok] ** 2 * n[ok]) / np.sum(n[ok])))


def row(rig: str, method: str, errors: dict, rms: float, seconds: float) -> str:
    c, r = errors["centre"] * MM_PER_UNIT, errors["rotation_deg"]
    f, p = errors["focal_pct"], errors["principal_px"]
    return (f"| {rig} | {method} | {np.median(c):.2f} / {c.max():.2f} | {np.median(r):.3f} / {r.max():.3f} | "
            f"{np.median(f):.3f} / {f.max():.3f} | {np.median(p):.2f} / {p.max():.2f} | {rms:.3f} | {seconds:.1f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", default="ring5,dome10,dome31")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--max-frames", type=int, default=300, help="frames mvboot samples per video")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root", default=str(Path(tempfile.gettempdir()) / "mvboot_bench_calibrate"),
                    help="folder for the rendered footage (reused when present)")
    ap.add_argument("--aniposelib", default=None, metavar="PYTHON",
                    help="an interpreter with aniposelib installed; runs it on the same videos")
    args = ap.parse_args(argv)
    root = Path(args.root)
    lines = ["| rig | method | centre mm (median / max) | rotation ° (median / max) | focal % (median / max) | "
             "principal point px (median / max) | RMS px | time s |", "|--|--|--|--|--|--|--|--|"]
    for rig in args.rigs.split(","):
        if rig not in RIGS:
            raise SystemExit(f"--rigs: unknown rig {rig!r}; choose from {', '.join(RIGS)}")
        folder = render(root, rig, args.frames, args.seed)
        spec, _, _ = read_board_truth(folder)
        truth = read_panoptic(next(folder.glob("calibration_*.json")), camera_type=None)
        det, est, rms, t_det, t_all = run_mvboot(folder, spec, args.max_frames)
        lines.append(row(rig, f"mvboot (detect {t_det:.0f} s)", rig_errors(est, truth), rms, t_all))
        floor, t_floor = noise_floor(truth, det, spec)
        lines.append(row(rig, "noise floor (BA from the truth)", rig_errors(floor, truth),
                         reprojection_rms(floor, det, spec), t_floor))
        if args.aniposelib:
            ani, t_ani, _ = run_aniposelib(args.aniposelib, folder, spec, det.names)
            lines.append(row(rig, "aniposelib 0.8.0 calibrate_videos", rig_errors(ani, truth),
                             reprojection_rms(ani, det, spec), t_ani))
        print("\n".join(lines[-(3 if args.aniposelib else 2):]), flush=True)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
