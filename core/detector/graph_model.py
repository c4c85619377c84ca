"""Converted TFLite networks as mvboot checkpoints, and the runtimes that run them.

A *graph checkpoint* (format "mvboot-graph") holds everything needed without the `.tflite` file: the original
flatbuffer bytes (the template: its operators rebuild the network, and fine-tuned weights are written back into its
constant buffers), the weights as a torch state dict (trainable, float32), what the network is (`task`:
"hand_landmark" or "palm_detection"; `arch`: "mediapipe", "mediapipe-lite" or "mediapipe-palm") and where it came
from (`source`).

Two runtimes take `x (N, S, S, 3)` float32 NHWC and return the graph's outputs as numpy arrays:
- `TorchRunner`: the `GraphNet` (what training uses);
- `LiteRTRunner`: the reference TFLite runtime (`ai-edge-litert`) on the template with the current weights written
  back (fp16, the file's own storage type) — the same operators, at the reference runtime's speed.
"""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path

import numpy as np
import torch

from core.detector.checkpoint import GRAPH_FORMAT as FORMAT
from core.detector.checkpoint import load_raw, save_checkpoint
from core.detector.graph_net import GraphNet, tflite_layout
from core.detector.tflite_graph import Graph, buffer_views, read_graph

TASKS = ("hand_landmark", "palm_detection")


def sha256_of(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def convert_tflite(src: str | Path, dst: str | Path, task: str, arch: str, expected_sha256: str | None = None
                   ) -> Path:
    """Convert a `.tflite` file into a graph checkpoint at `dst` (atomically); ValueError naming the file on a sha256
    mismatch, a corrupt file or an unsupported operator."""
    src = Path(src)
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, not {task!r}")
    data = src.read_bytes()
    digest = sha256_of(data)
    if expected_sha256 is not None and digest != expected_sha256:
        raise ValueError(f"{src}: sha256 {digest[:12]}… does not match the expected {expected_sha256[:12]}… "
                         f"(truncated or tampered file; delete it and fetch again)")
    graph = read_graph(data, str(src))
    net = GraphNet(graph)  # builds every operator once: an unsupported one fails here, before anything is written
    save_checkpoint(dst, {"task": task, "arch": arch, "state_dict": net.state_dict(),
                          "template": torch.frombuffer(bytearray(data), dtype=torch.uint8),
                          "source": {"file": src.name, "sha256": digest}, "metrics": []}, fmt=FORMAT)
    return Path(dst)


class GraphModel:
    """A loaded graph checkpoint: `net` (GraphNet, trainable), `graph`, `template` bytes, `task`, `arch`."""

    def __init__(self, net: GraphNet, template: bytes, task: str, arch: str, source: dict | None = None,
                 metrics: list | None = None, path: str = ""):
        self.net, self.template, self.task, self.arch = net, template, task, arch
        self.graph: Graph = net.graph
        self.source = source or {}
        self.metrics = metrics or []
        self.path = path

    @classmethod
    def from_checkpoint(cls, ckpt: dict, path: str | Path, best: bool = True) -> GraphModel:
        """Rebuild the network from the stored flatbuffer's operators, then set the stored (trained) weights."""
        try:
            sd = ckpt.get("best_state_dict") if best and ckpt.get("best_state_dict") is not None else ckpt["state_dict"]
            template = bytes(ckpt["template"].numpy().tobytes())
            task, arch = ckpt["task"], ckpt["arch"]
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"{path}: not a complete graph checkpoint ({type(exc).__name__}: {exc})") from None
        net = GraphNet(read_graph(template, str(path)))
        own = net.state_dict()
        if set(own) != set(sd) or any(own[k].shape != sd[k].shape for k in own):
            raise ValueError(f"{path}: weights do not fit the stored graph")
        net.load_state_dict({k: v.float() for k, v in sd.items()})
        return cls(net, template, task, arch, ckpt.get("source"), ckpt.get("metrics"), str(path))

    @classmethod
    def load(cls, path: str | Path) -> GraphModel:
        return cls.from_checkpoint(load_raw(path, FORMAT), path)

    def written_back(self) -> bytes:
        """The template flatbuffer with the network's current weights written into its constant buffers (fp16 where
        the file stores fp16), every operator and tensor unchanged."""
        data = bytearray(self.template)
        views = buffer_views(data)
        g = self.graph
        for key, p in self.net.params.items():
            t = int(key[1:])
            b = g.sources.get(t)
            arr = tflite_layout(p, self.net.layout[t], g.shapes[t])
            if b is None:
                raise ValueError(f"{self.path}: weight {g.names[t]!r} has no fp16 buffer to write back into")
            new = arr.astype(np.float16)
            if not np.all(np.isfinite(new)):
                raise ValueError(f"{self.path}: weight {g.names[t]!r} is not finite (or overflows fp16)")
            views[b][:] = np.frombuffer(new.tobytes(), np.uint8)
        return bytes(data)


def export_tflite(src: str | Path, dst: str | Path) -> Path:
    """Write the graph checkpoint `src` as a `.tflite` file (its best weights in the original graph), atomically."""
    data = GraphModel.load(src).written_back()
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(dst)
    return dst


# -- runtimes ---------------------------------------------------------------------------------------------------
class TorchRunner:
    def __init__(self, net: GraphNet, threads: int | None = None):
        self.net = net.eval()
        self.threads = threads

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        if self.threads is not None and torch.get_num_threads() != self.threads:
            torch.set_num_threads(int(self.threads))
        with torch.inference_mode():
            return [o.numpy() for o in self.net(torch.from_numpy(np.ascontiguousarray(x, np.float32)))]


class LiteRTRunner:
    """The reference runtime on a flatbuffer in memory. `max_batch` > 1 resizes the interpreter to run crops
    together; measured here (2 threads, landmark network) one crop at a time was as fast or faster (209 crops/s
    at 1, 195 at 8, 166-174 at 16-32), so 1 is the default."""

    def __init__(self, data: bytes, graph: Graph, threads: int | None = 2, max_batch: int = 1):
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError as exc:  # the package is a dependency; this names it if an environment lacks it
            raise RuntimeError(f"the TFLite runtime is not installed ({exc}); pip install ai-edge-litert") from None
        self._it = Interpreter(model_content=bytes(data), num_threads=threads or 2)
        self._names = [graph.names[t] for t in graph.outputs]
        self._shapes = [graph.shapes[t][1:] for t in graph.outputs]
        self._batch = 0
        # A RESHAPE stored for batch 1 (the palm model's) folds a batch into its next axis, and what follows mixes
        # the samples: such graphs run one sample at a time.
        self.max_batch = 1 if any(op.kind == "RESHAPE" for op in graph.ops) else int(max_batch)
        self._lock = threading.Lock()

    def _resize(self, n: int) -> None:
        if n != self._batch:
            d = self._it.get_input_details()[0]
            self._it.resize_tensor_input(d["index"], [n, *d["shape"][1:]])
            self._it.allocate_tensors()
            self._out = {o["name"]: o["index"] for o in self._it.get_output_details()}
            self._batch = n

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        x = np.ascontiguousarray(x, np.float32)
        chunks = []
        with self._lock:
            for i in range(0, len(x), self.max_batch):
                part = x[i:i + self.max_batch]
                self._resize(len(part))
                self._it.set_tensor(self._it.get_input_details()[0]["index"], part)
                self._it.invoke()
                chunks.append([self._it.get_tensor(self._out[n]).reshape(len(part), *shape)
                               for n, shape in zip(self._names, self._shapes, strict=True)])
        return [np.concatenate([c[k] for c in chunks]) for k in range(len(self._names))]


def make_runner(model: GraphModel, runtime: str = "auto", threads: int | None = None):
    """"litert" (the reference runtime on the written-back graph), "torch", or "auto" (litert when installed)."""
    if runtime not in ("auto", "litert", "torch"):
        raise ValueError(f"runtime must be auto, litert or torch, not {runtime!r}")
    if runtime in ("auto", "litert"):
        try:
            return LiteRTRunner(model.written_back(), model.graph, threads=threads)
        except RuntimeError:
            if runtime == "litert":
                raise
    return TorchRunner(model.net, threads=threads)
