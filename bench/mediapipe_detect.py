"""MediaPipe hand landmark model as a subprocess adapter (runs in the separate mediapipe environment).

mediapipe 0.10.21 (the last release shipping the legacy `.tflite` files) pins numpy < 2, so it lives in its own
virtual environment (e.g. /work/mpenv) and never in the main one. This script only needs that environment; the main
code talks to it through `core.detector.mediapipe.MediaPipeDetector` (JSON over stdin/stdout).

The hand landmark model (`hand_landmark_full.tflite`, 224×224 RGB in [0, 1]) runs alone, without the palm detector,
through a small MediaPipe graph (ImageToTensor → Inference (XNNPACK) → split → floats), so the hand presence score
that MediaPipe's own graphs only use as a gate is returned.

Usage:
    python mediapipe_detect.py IN.json OUT.json      # {"images": [paths], "boxes": [[cx, cy, side]], "hands"?}
    python mediapipe_detect.py --serve               # JSON lines on stdin: {"crops": "file.npy"} → one line out
Output: {"keypoints": [[[x, y] × 21]], "presence": [p], "handedness": [h], "z": [[21]]} with keypoints in image
pixels (paths mode) or crop pixels (crops mode); handedness is the model's score for a right hand.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

SIZE = 224


def _graph_config(model_path: str) -> str:
    return f"""
input_stream: "image"
output_stream: "landmarks"
output_stream: "hand_flag"
output_stream: "handedness"
node {{
  calculator: "ImageToTensorCalculator"
  input_stream: "IMAGE:image"
  output_stream: "TENSORS:input_tensors"
  options {{ [mediapipe.ImageToTensorCalculatorOptions.ext] {{
    output_tensor_width: {SIZE} output_tensor_height: {SIZE} keep_aspect_ratio: true
    output_tensor_float_range {{ min: 0.0 max: 1.0 }} border_mode: BORDER_ZERO }} }}
}}
node {{
  calculator: "InferenceCalculator"
  input_stream: "TENSORS:input_tensors"
  output_stream: "TENSORS:output_tensors"
  options {{ [mediapipe.InferenceCalculatorOptions.ext] {{ model_path: "{model_path}" delegate {{ xnnpack {{}} }} }} }}
}}
node {{
  calculator: "SplitTensorVectorCalculator"
  input_stream: "output_tensors"
  output_stream: "landmark_tensor"
  output_stream: "hand_flag_tensor"
  output_stream: "handedness_tensor"
  options {{ [mediapipe.SplitVectorCalculatorOptions.ext] {{
    ranges {{ begin: 0 end: 1 }} ranges {{ begin: 1 end: 2 }} ranges {{ begin: 2 end: 3 }} }} }}
}}
node {{ calculator: "TensorsToFloatsCalculator"
       input_stream: "TENSORS:landmark_tensor" output_stream: "FLOATS:landmarks" }}
node {{ calculator: "TensorsToFloatsCalculator"
       input_stream: "TENSORS:hand_flag_tensor" output_stream: "FLOAT:hand_flag" }}
node {{ calculator: "TensorsToFloatsCalculator"
       input_stream: "TENSORS:handedness_tensor" output_stream: "FLOAT:handedness" }}
"""


class LandmarkModel:
    def __init__(self, variant: str = "full"):
        import mediapipe as mp
        from mediapipe.python import packet_creator

        self.packet_creator = packet_creator

        root = Path(mp.__file__).parent
        model = root / "modules" / "hand_landmark" / f"hand_landmark_{variant}.tflite"
        if not model.is_file():
            raise SystemExit(f"{model}: not found (mediapipe 0.10.21 ships it)")
        self.mp = mp
        self.graph = mp.CalculatorGraph(graph_config=_graph_config(str(model)))
        self.out: dict[str, object] = {}
        from mediapipe.python import packet_getter as getter
        self.graph.observe_output_stream("landmarks", lambda s, p: self.out.__setitem__("lm", getter.get_float_list(p)))
        self.graph.observe_output_stream("hand_flag", lambda s, p: self.out.__setitem__("flag", getter.get_float(p)))
        self.graph.observe_output_stream("handedness", lambda s, p: self.out.__setitem__("hd", getter.get_float(p)))
        self.graph.start_run()
        self.t = 0

    def __call__(self, crop: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Landmarks (21, 3) in crop pixels of a (S, S, 3) RGB uint8 crop, presence, handedness."""
        S = crop.shape[0]
        im = self.mp.Image(image_format=self.mp.ImageFormat.SRGB, data=np.ascontiguousarray(crop))
        self.out.clear()
        pkt = self.packet_creator.create_image(im).at(self.t)
        self.t += 1
        self.graph.add_packet_to_input_stream("image", pkt)
        self.graph.wait_until_idle()
        lm = np.asarray(self.out["lm"], np.float64).reshape(21, 3)
        lm[:, :2] *= S / SIZE
        flag, hd = float(self.out["flag"]), float(self.out["hd"])
        if not 0.0 <= flag <= 1.0:  # raw logit in some model versions
            flag = 1.0 / (1.0 + np.exp(-flag))
        return lm, flag, hd

    def close(self) -> None:
        self.graph.close()


def _crop(image: np.ndarray, box) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    cx, cy, side = (float(v) for v in box)
    k = SIZE / side
    M = np.array([[k, 0, (SIZE - 1) / 2 - k * cx], [0, k, (SIZE - 1) / 2 - k * cy]])
    return cv2.warpAffine(image, M, (SIZE, SIZE), flags=cv2.INTER_LINEAR), M


def run_paths(model: LandmarkModel, req: dict) -> dict:
    import cv2

    out = {"keypoints": [], "presence": [], "handedness": [], "z": []}
    for path, box in zip(req["images"], req["boxes"], strict=True):
        bgr = cv2.imread(path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"{path}: cannot be read")
        crop, M = _crop(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), box)
        lm, p, h = model(crop)
        k = M[0, 0]
        xy = (lm[:, :2] - M[:, 2]) / k
        out["keypoints"].append(xy.tolist())
        out["presence"].append(p)
        out["handedness"].append(h)
        out["z"].append(lm[:, 2].tolist())
    return out


def run_crops(model: LandmarkModel, req: dict) -> dict:
    crops = np.load(req["crops"])
    out = {"keypoints": [], "presence": [], "handedness": [], "z": []}
    for c in crops:
        lm, p, h = model(c)
        out["keypoints"].append(lm[:, :2].tolist())
        out["presence"].append(p)
        out["handedness"].append(h)
        out["z"].append(lm[:, 2].tolist())
    return out


def main(argv: list[str]) -> int:
    variant = "full"
    if "--lite" in argv:
        argv = [a for a in argv if a != "--lite"]
        variant = "lite"
    model = LandmarkModel(variant)
    try:
        if argv and argv[0] == "--serve":
            print(json.dumps({"ready": True, "variant": variant}), flush=True)
            for line in sys.stdin:
                if not line.strip():
                    continue
                req = json.loads(line)
                try:
                    res = run_crops(model, req) if "crops" in req else run_paths(model, req)
                except Exception as exc:  # noqa: BLE001 - reported to the caller, the server keeps running
                    res = {"error": f"{type(exc).__name__}: {exc}"}
                print(json.dumps(res), flush=True)
            return 0
        if len(argv) != 2:
            print(__doc__, file=sys.stderr)
            return 2
        req = json.loads(Path(argv[0]).read_text())
        Path(argv[1]).write_text(json.dumps(run_crops(model, req) if "crops" in req else run_paths(model, req)))
        return 0
    finally:
        model.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
