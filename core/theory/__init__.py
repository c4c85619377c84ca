"""When does multiview bootstrapping work? The analytic results of Simon et al. (CVPR 2017), Section 5.

Modules: `results` (Results 1–3 and `predict`), `binomial` (exact binomial tails in log space), `inverse`
(`min_views`, `min_pck`: the inverse questions), `montecarlo` (the empirical check of Result 1 on a real rig).
The results' public names are importable from here.
"""

from core.theory.results import (
    Prediction,
    false_triangulation,
    log_false_triangulation,
    log_frame_rates,
    log_point_rates,
    log_q_n,
    log_support_tail,
    pair_probability,
    predict,
    support_probability,
)

__all__ = [
    "Prediction", "false_triangulation", "log_false_triangulation", "log_frame_rates", "log_point_rates", "log_q_n",
    "log_support_tail", "pair_probability", "predict", "support_probability",
]
