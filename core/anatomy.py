"""The hand's proportions, in units of hand length (wrist to middle fingertip): what the product's checks and
visibility assume of a human hand, and what the synthetic renderer draws.

Rows thumb .. little (core.skeleton.FINGER_NAMES).
"""

from __future__ import annotations

import numpy as np

# Surface radii at the four keypoints of each finger (base, j2, j3, tip), units of hand length.
FINGER_RADII = np.array([
    [0.068, 0.056, 0.050, 0.043],
    [0.052, 0.047, 0.041, 0.036],
    [0.054, 0.048, 0.042, 0.037],
    [0.051, 0.045, 0.040, 0.035],
    [0.045, 0.040, 0.035, 0.031],
])

# Anthropometric ranges of each bone as a fraction of hand length, in core.skeleton.BONES order
# (per finger: wrist->base, base->j2, j2->j3, j3->tip). The per-finger bone checks
# (core.fingers.geometry) use them; so do tests, as a sanity check of sampled hands.
BONE_FRACTION_RANGE = np.array([
    [0.12, 0.18], [0.16, 0.25], [0.12, 0.18], [0.10, 0.15],      # thumb
    [0.41, 0.50], [0.19, 0.27], [0.11, 0.16], [0.10, 0.14],      # index
    [0.42, 0.48], [0.21, 0.29], [0.13, 0.19], [0.11, 0.15],      # middle
    [0.40, 0.48], [0.19, 0.27], [0.12, 0.18], [0.10, 0.145],     # ring
    [0.36, 0.47], [0.15, 0.21], [0.09, 0.13], [0.085, 0.125],    # little
])
