"""`mvboot theory`: Section 5's analytic TP / FP / FDR of multiview verification, Fig. 6, and recommendations.

    mvboot theory --views 31 --inliers 3 --pck 0.5 --sigma 4 --width 368 --keypoints 21 [--json]
    mvboot theory --plot fig6.png
    mvboot theory --recommend --pck 0.6 --fdr 0.01 [--tp 0.9] [--json]     smallest number of views
    mvboot theory --recommend --views 31 --fdr 0.01 [--tp 0.9] [--json]    smallest detector PCK
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from core import theory
from core.theory import inverse as theory_inverse

DEFAULT_VIEWS = 31
DEFAULT_PCK = 0.5


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "theory",
        help="when does multiview bootstrapping work: analytic TP/FP/FDR (paper §5), Fig. 6, recommendations",
        description="Analytic false-triangulation, true/false-positive and false-discovery rates of multiview "
                    "verification (Simon et al. 2017, Section 5, Results 1-3); Fig. 6; the number of views or the "
                    "detector PCK needed for a target TP and FDR.")
    p.add_argument("--views", "-V", type=int, default=None, help=f"number of camera views V (default {DEFAULT_VIEWS})")
    p.add_argument("--inliers", "-n", type=int, default=3, help="minimum number of inlier views n (default 3)")
    p.add_argument("--pck", type=float, default=None,
                   help=f"detector PCK at threshold sigma, in [0, 1] (default {DEFAULT_PCK})")
    p.add_argument("--sigma", type=float, default=4.0, help="inlier / PCK threshold in pixels (default 4)")
    p.add_argument("--width", "-w", type=float, default=368.0, help="image (crop) side w in pixels (default 368)")
    p.add_argument("--keypoints", "-P", type=int, default=21, help="keypoints per frame P (default 21)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="PNG", default=None,
                   help="draw the Fig. 6 curves (TP, FP vs PCK for V = 5 and 31, n = 2..5; FDR) to this file")
    p.add_argument("--recommend", action="store_true",
                   help="with --pck: the smallest number of views reaching --tp/--fdr; "
                        "with --views: the smallest detector PCK")
    p.add_argument("--tp", type=float, default=None, help="target frame true-positive rate (with --recommend)")
    p.add_argument("--fdr", type=float, default=None, help="target false discovery rate (with --recommend)")
    p.add_argument("--max-views", type=int, default=500, help="largest rig --recommend considers (default 500)")
    p.set_defaults(func=run)


def _fmt(x: float) -> str:
    if 0.999 < x < 1.0:  # show how far from 1, which is what matters for TP near 1
        return f"{x:.10f} (1 - {1.0 - x:.4e})"
    return f"{x:.6g}" if x >= 1e-4 or x == 0 else f"{x:.4e}"


def run(args: argparse.Namespace) -> int:
    if (args.tp is not None or args.fdr is not None) and not args.recommend:
        raise ValueError("--tp and --fdr are targets for --recommend")
    if args.plot:
        if args.recommend:
            raise ValueError("--plot and --recommend are separate modes; run them one at a time")
        path = plot_fig6(args.plot, sigma=args.sigma, width=args.width, keypoints=args.keypoints)
        if args.json:
            print(json.dumps({"plot": path}))
        else:
            print(f"wrote {path}")
        return 0
    if args.recommend:
        return _recommend(args)
    views = DEFAULT_VIEWS if args.views is None else args.views
    pck = DEFAULT_PCK if args.pck is None else args.pck
    pred = theory.predict(views, args.inliers, pck, args.sigma, args.width, args.keypoints)
    out = pred.as_dict()
    if args.json:
        print(json.dumps(out))
        return 0
    q2 = float(theory.pair_probability(args.sigma, args.width))
    s = float(theory.support_probability(args.sigma, args.width))
    qn = math.exp(float(theory.log_q_n(views, args.inliers, args.sigma, args.width)))
    rows = [
        ("q2", "pair of random points triangulates within sigma (2σ/w)", q2),
        ("pi s^2/w^2", "a further view supports it", s),
        ("q_n", "a given pair yields >= n inliers", qn),
        ("FT_n", "false triangulation, random points (Result 1)", out["ft"]),
        ("TP_p", "point accepted and correct (Result 2)", out["tp_point"]),
        ("FP_p", "point accepted but wrong (Result 2)", out["fp_point"]),
        ("TP", "frame: all P keypoints correct (Result 3)", out["tp_frame"]),
        ("FP", "frame: accepted with >= 1 wrong keypoint (Result 3)", out["fp_frame"]),
        ("FDR", "FP / (TP + FP)", out["fdr"]),
    ]
    print(f"Multiview verification theory (Simon et al. 2017, §5): V = {views} views, n = {args.inliers} inliers, "
          f"PCK = {pck:g}, σ = {args.sigma:g} px, w = {args.width:g} px, P = {args.keypoints} keypoints")
    for name, what, value in rows:
        print(f"  {name:<11} {what:<56} {_fmt(value)}")
    return 0


def _recommend(args: argparse.Namespace) -> int:
    if args.tp is None and args.fdr is None:
        raise ValueError("--recommend needs a target: --fdr and/or --tp")
    if args.pck is not None and args.views is not None:
        raise ValueError("--recommend answers one question: give --pck (to get the views needed) "
                         "or --views (to get the PCK needed), not both")
    if args.pck is None and args.views is None:
        raise ValueError("--recommend needs --pck (to get the views needed) or --views (to get the PCK needed)")
    targets = {"target_tp": args.tp, "target_fdr": args.fdr}
    wanted = " and ".join(f"{k} {op} {v:g}" for k, op, v in (("TP", ">=", args.tp), ("FDR", "<=", args.fdr))
                          if v is not None)
    if args.pck is not None:
        V = theory_inverse.min_views(args.pck, args.inliers, args.sigma, args.width, args.keypoints, tp=args.tp,
                             fdr=args.fdr, max_views=args.max_views)
        if V is None:
            raise ValueError(f"no rig of up to {args.max_views} views reaches {wanted} with PCK = {args.pck:g}, "
                             f"n = {args.inliers} (try a larger --max-views, another --inliers, or a better detector)")
        pck = args.pck
    else:
        V = args.views
        pck = theory_inverse.min_pck(V, args.inliers, args.sigma, args.width, args.keypoints, tp=args.tp, fdr=args.fdr)
    pred = theory.predict(V, args.inliers, pck, args.sigma, args.width, args.keypoints).as_dict()
    result = {"views": int(V), "pck": float(pck), "inliers": args.inliers, "sigma": args.sigma, "width": args.width,
              "keypoints": args.keypoints, **targets, **pred}
    if args.json:
        print(json.dumps(result))
        return 0
    setting = f"n = {args.inliers}, σ = {args.sigma:g} px, w = {args.width:g} px, P = {args.keypoints}"
    if args.pck is not None:
        print(f"{V} views needed for {wanted} with PCK = {pck:g} ({setting})")
    else:
        print(f"PCK >= {pck:.4f} needed for {wanted} with V = {V} views ({setting})")
    print(f"  at that setting: TP = {_fmt(pred['tp_frame'])}, FP = {_fmt(pred['fp_frame'])}, "
          f"FDR = {_fmt(pred['fdr'])}, FT_n = {_fmt(pred['ft'])}")
    if args.tp is None and pred["tp_frame"] < 0.5:
        print(f"  note: only {pred['tp_frame']:.3g} of good frames would be accepted; add --tp to ask for more")
    return 0


def plot_fig6(path: str, *, sigma: float = 4.0, width: float = 368.0, keypoints: int = 21,
              views: tuple[int, ...] = (5, 31), inliers: tuple[int, ...] = (2, 3, 4, 5)) -> str:
    """Fig. 6 of the paper: (a) TP and FP against PCK for each V (colour) and n (line style); (b) FDR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    theory.predict(max(views), max(inliers), 0.5, sigma, width, keypoints)  # validate before drawing
    pck = np.linspace(0.0, 1.0, 401)
    colours = {5: "tab:green", 31: "tab:orange"}
    styles = ["-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1))]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for V in views:
        for i, n in enumerate(inliers):
            if n > V:
                continue
            pred = theory.predict(V, n, pck, sigma, width, keypoints)
            kw = dict(color=colours.get(V), ls=styles[i % len(styles)], lw=1.6, label=f"V={V}, n={n}")
            axes[0].plot(pck, pred.tp_frame, **kw)
            axes[1].semilogy(pck, np.maximum(pred.fp_frame, 1e-300), **kw)
            axes[2].semilogy(pck, np.maximum(pred.fdr, 1e-300), **kw)
    unit = "frame" if keypoints > 1 else "point"
    axes[0].set(title=f"(a) TP ({unit}, P={keypoints})", xlabel="PCK$_\\sigma$", ylabel="TP", ylim=(-0.02, 1.02))
    axes[1].set(title=f"(a) FP ({unit}, P={keypoints})", xlabel="PCK$_\\sigma$", ylabel="FP", ylim=(1e-12, 1.5))
    axes[2].set(title="(b) FDR = FP / (TP + FP)", xlabel="PCK$_\\sigma$", ylabel="FDR", ylim=(1e-12, 1.5))
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.set_xlim(0, 1)
    axes[0].legend(fontsize=8, ncol=2)
    fig.suptitle(f"Multiview verification (Simon et al. 2017, Fig. 6): σ = {sigma:g} px, w = {width:g} px")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
