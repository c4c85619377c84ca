"""A learned per-finger verifier: the chance that a triangulated finger is wrong, from its 3D shape, the views'
agreement on it and the rule checks of core.fingers.checks, with the evidence that weighs most.

A logistic regression over standardised per-finger features (FEATURES, computed by
core.fingers.checks.finger_features). Its parameters ship in
core/fingers/verifier.json, written by bench/train_finger_verifier.py from synthetic captures rendered for training
only (the file records their seeds, looks, rigs and settings); the decision threshold is chosen on those captures.
Every feature is relative — to the hand's palm length, to its own bones, to its own median residual and inlier
count — so other rigs, world units and image sizes need no retraining to be read the same way.

Shapes: F frames, V views, 5 fingers (core.skeleton order), K = len(FEATURES) features.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_PATH = Path(__file__).with_name("verifier.json")

# name → (direction, what it says when it is the strongest evidence for "wrong"). Direction +1: only a higher
# value may count towards "wrong", -1 only a lower one (the fit keeps those weights' signs, so a quirk of the
# training captures cannot turn a sign of a wrong finger into one of a right finger); 0: either way, and the text
# reads "when higher|when lower".
FEATURES: dict[str, tuple[int, str]] = {
    "longest_bone": (+1, "its longest phalanx is long for a hand this size"),
    "shortest_bone": (0, "its shortest phalanx is long against the hand's own bones|"
                         "its shortest phalanx is short against the hand's own bones"),
    "bone_spread": (+1, "its phalanges are out of proportion to each other"),
    "on_neighbour": (+1, "much of it lies on another finger's chain"),
    "neighbour_distance": (-1, "it runs close to another finger"),
    "palm_height": (-1, "a joint lies close to the palm's plane, over the palm"),
    "sharpest_bend": (0, "one of its joints is bent sharply|it is drawn straighter than right fingers are"),
    "opposite_bends": (+1, "neighbouring joints bend in opposite directions"),
    "sideways": (0, "it bends sideways at its knuckle|it runs straight on from its metacarpal"),
    "tip_reach": (0, "its tip lies far from the wrist|its tip lies close to the wrist"),
    "tip_height": (0, "its tip lies far off the palm's plane|its tip lies close to the palm's plane"),
    "thumb_distance": (-1, "the thumb runs close to another finger"),
    "inlier_share": (-1, "few of the views that see it agree on it"),
    "weakest_joint_share": (-1, "few views agree on one of its joints"),
    "inliers_vs_hand": (-1, "fewer views agree on it than on the rest of the hand"),
    "residual_vs_hand": (0, "its agreeing views fit it worse than the rest of the hand|"
                            "its agreeing views fit it more tightly than the rest of the hand"),
    "residual_all_views": (+1, "the views that see it disagree with it by much"),
    "disagreeing_views": (+1, "many views that see it put it elsewhere"),
    "untriangulated": (+1, "some of its joints were not triangulated"),
    "wrist_share": (-1, "few views agree on the wrist"),
    "jump": (+1, "it jumps away from its shape in the frames around it"),
    "jump_vs_typical": (+1, "it changes shape between frames far more than this hand's fingers usually do"),
    "rule_collapsed": (+1, "the collapsed check flags it"),
    "rule_through_palm": (+1, "the through-palm check flags it"),
    "rule_bent_backwards": (+1, "the bent-backwards check flags it"),
    "rule_thumb_through_finger": (+1, "the thumb-through-finger check flags it"),
    "rule_bone_too_long": (+1, "the bone-too-long check flags it"),
    "rule_unsteady": (+1, "the unsteady check flags it"),
    "is_thumb": (0, "it is the thumb|it is not the thumb"),
    "is_index": (0, "it is the index finger|it is not the index finger"),
    "is_middle": (0, "it is the middle finger|it is not the middle finger"),
    "is_ring": (0, "it is the ring finger|it is not the ring finger"),
    "is_little": (0, "it is the little finger|it is not the little finger"),
}
FEATURE_NAMES = tuple(FEATURES)
FEATURE_SIGNS = np.array([FEATURES[k][0] for k in FEATURE_NAMES])


@dataclass(frozen=True)
class FingerVerifier:
    """A trained logistic verifier: features are clipped to [low, high], NaN filled with `fill`, standardised
    with `mean` and `scale`, then p(wrong) = sigmoid(bias + weights · z). Flags where p > threshold."""

    features: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    fill: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float
    threshold: float
    trained_on: dict[str, Any] = field(default_factory=dict)

    def standardised(self, X: np.ndarray) -> np.ndarray:
        """(..., K) features → (..., K) standardised inputs."""
        X = np.asarray(X, np.float64)
        X = np.where(np.isfinite(X), X, self.fill)
        return (np.clip(X, self.low, self.high) - self.mean) / self.scale

    def contributions(self, X: np.ndarray) -> np.ndarray:
        """(..., K) each feature's share of the log-odds of "wrong" (weight × standardised value)."""
        return self.standardised(X) * self.weights

    def probability(self, X: np.ndarray) -> np.ndarray:
        """(...,) the chance that each finger is wrong."""
        z = self.bias + self.contributions(X).sum(-1)
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def to_dict(self) -> dict[str, Any]:
        arr = {k: [float(v) for v in getattr(self, k)] for k in ("low", "high", "fill", "mean", "scale", "weights")}
        return {"model": "logistic", "features": list(self.features), **arr, "bias": float(self.bias),
                "threshold": float(self.threshold), "trained_on": self.trained_on}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "verifier") -> FingerVerifier:
        if d.get("model") != "logistic" or list(d.get("features", [])) != list(FEATURE_NAMES):
            raise ValueError(f"{source}: not a finger verifier for this version's features ({FEATURE_NAMES[0]}..)")
        arr = {k: np.asarray(d[k], np.float64) for k in ("low", "high", "fill", "mean", "scale", "weights")}
        return cls(features=tuple(d["features"]), bias=float(d["bias"]), threshold=float(d["threshold"]),
                   trained_on=dict(d.get("trained_on", {})), **arr)

    def save(self, path: str | Path) -> None:
        """Writes the JSON next to `path` under a temporary name, then renames it into place."""
        path = Path(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(self.to_dict(), fh, indent=1)
            fh.write("\n")
        os.chmod(tmp, 0o644)  # a package data file, readable like the rest
        os.replace(tmp, path)


def load_verifier(path: str | Path = DEFAULT_PATH) -> FingerVerifier:
    """The verifier stored at `path` (default: the one shipped with the package)."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read the finger verifier ({e})") from e
    return FingerVerifier.from_dict(d, str(path))


_SHIPPED: list[FingerVerifier] = []


def shipped_verifier() -> FingerVerifier:
    """The package's verifier, read once."""
    if not _SHIPPED:
        _SHIPPED.append(load_verifier())
    return _SHIPPED[0]


def fit_logistic(Z: np.ndarray, y: np.ndarray, l2: float = 1.0, signs: np.ndarray | None = None,
                 iterations: int = 50) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression by Newton's method on standardised inputs Z (N, K), labels y (N,).
    `signs` (K,): +1 / -1 keep that weight ≥ 0 / ≤ 0 (a weight that would cross is held at 0 and the rest refit),
    0 leaves it free. Returns (weights (K,), bias); the bias is not regularised."""
    K = Z.shape[1]
    signs = np.zeros(K) if signs is None else np.asarray(signs, np.float64)
    free = np.ones(K, bool)
    while True:
        w, b = _newton_logistic(Z[:, free], y, l2, iterations)
        full = np.zeros(K)
        full[free] = w
        crossed = full * signs < 0
        if not crossed.any():
            return full, b
        free &= ~crossed


def _newton_logistic(Z: np.ndarray, y: np.ndarray, l2: float, iterations: int) -> tuple[np.ndarray, float]:
    N, K = Z.shape
    A = np.concatenate([Z, np.ones((N, 1))], 1)
    w = np.zeros(K + 1)
    sw = np.ones(N)
    reg = np.full(K + 1, l2)
    reg[-1] = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -50, 50)))
        g = A.T @ (sw * (p - y)) + reg * w
        H = (A * (sw * p * (1 - p))[:, None]).T @ A + np.diag(reg) + 1e-9 * np.eye(K + 1)
        step = np.linalg.solve(H, g)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return w[:-1], float(w[-1])


def _evidence(name: str, z: float) -> str:
    """What feature `name` says at standardised value z."""
    text = FEATURES[name][1]
    high, _, low = text.partition("|")
    return high if z > 0 or not low else low


def explain(verifier: FingerVerifier, x: np.ndarray, prob: float) -> str:
    """One finger's reason: its chance of being wrong and its strongest evidence (largest contributions)."""
    z = verifier.standardised(x)
    c = z * verifier.weights
    top = [k for k in np.argsort(-c)[:2] if c[k] > 0]
    said = " and ".join(_evidence(verifier.features[k], z[k]) for k in top) or "no single feature stands out"
    return f"the verifier gives it a {prob:.2f} chance of being wrong: its strongest evidence is that {said}"
