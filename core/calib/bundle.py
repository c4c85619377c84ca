"""Bundle adjustment of a rig and the board poses it saw, by `scipy.optimize.least_squares`.

Parameters: per camera (rvec 3, t 3, fx fy cx cy 4, k1 k2 p1 p2 k3 5) = 15, per board pose (rvec 3, t 3) = 6.
The residuals are the reprojection errors (px) of every board corner observation, computed in one vectorised
pass over observations; each row depends on one camera and one board pose, which the Jacobian's sparsity
structure (`jac_sparsity`) tells the solver, so finite differences need ~21 evaluations whatever the rig's size.
The gauge is fixed by holding one camera's pose; the board's square size fixes the scale. A robust loss takes
the first hit of outliers; observations beyond a threshold are then dropped and the problem solved again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from core.camera import distort_normalized, matrix_to_rodrigues, rodrigues_to_matrix
from core.reprojection import pixel_distance

VERBOSE = 0
STABLE_FRACTION = 1e-3  # outlier rounds stop once fewer observations than this change sides
N_CAM, N_BOARD = 15, 6
POSE, FOCAL, PRINCIPAL, RADIAL12, TANGENTIAL, K3 = (slice(0, 6), slice(6, 8), slice(8, 10), slice(10, 12),
                                                    slice(12, 14), 14)


@dataclass
class RigState:
    """Cameras (world → camera) and board poses (board → world)."""

    K: np.ndarray      # (V, 3, 3)
    dist: np.ndarray   # (V, 5)
    R: np.ndarray      # (V, 3, 3)
    t: np.ndarray      # (V, 3)
    Rb: np.ndarray     # (F, 3, 3)
    tb: np.ndarray     # (F, 3)

    def copy(self) -> RigState:
        return RigState(*(a.copy() for a in (self.K, self.dist, self.R, self.t, self.Rb, self.tb)))


@dataclass
class Observations:
    """M corner observations: camera (M,), frame (M,), corner (M,) indices and pixels uv (M, 2)."""

    cam: np.ndarray
    frame: np.ndarray
    corner: np.ndarray
    uv: np.ndarray

    @classmethod
    def from_corners(cls, corners: np.ndarray, frames: np.ndarray | None = None) -> Observations:
        """Every finite corner of (F, V, N, 2), optionally only in frames (F,) bool."""
        seen = np.isfinite(corners[..., 0])
        if frames is not None:
            seen &= frames[:, None, None]
        f, v, n = np.nonzero(seen)
        return cls(v, f, n, corners[f, v, n])

    def subset(self, keep: np.ndarray) -> Observations:
        return Observations(self.cam[keep], self.frame[keep], self.corner[keep], self.uv[keep])

    def __len__(self) -> int:
        return len(self.cam)


def pack(state: RigState) -> np.ndarray:
    V, F = len(state.K), len(state.Rb)
    cams = np.zeros((V, N_CAM))
    cams[:, :3] = [matrix_to_rodrigues(R) for R in state.R]
    cams[:, 3:6] = state.t
    cams[:, 6:10] = np.stack([state.K[:, 0, 0], state.K[:, 1, 1], state.K[:, 0, 2], state.K[:, 1, 2]], -1)
    cams[:, 10:15] = state.dist
    boards = np.zeros((F, N_BOARD))
    boards[:, :3] = [matrix_to_rodrigues(R) for R in state.Rb]
    boards[:, 3:] = state.tb
    return np.concatenate([cams.ravel(), boards.ravel()])


def unpack(x: np.ndarray, V: int, F: int) -> RigState:
    cams = x[:V * N_CAM].reshape(V, N_CAM)
    boards = x[V * N_CAM:].reshape(F, N_BOARD)
    K = np.zeros((V, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = cams[:, 6], cams[:, 7], cams[:, 8], cams[:, 9], 1.0
    return RigState(K, cams[:, 10:15].copy(), rodrigues_to_matrix(cams[:, :3]), cams[:, 3:6].copy(),
                    rodrigues_to_matrix(boards[:, :3]), boards[:, 3:].copy())


def project(x: np.ndarray, V: int, F: int, obs: Observations, obj: np.ndarray) -> np.ndarray:
    """Pixels (M, 2) of the observed corners under parameters x.

    Every board corner is moved into every camera with two matrix products ((F, N) points, then (V, F·N)), which
    is cheaper than a 3 × 3 product per observation while V·F·N is within a few times M, and then gathered.
    """
    cams = x[:V * N_CAM].reshape(V, N_CAM)
    boards = x[V * N_CAM:].reshape(F, N_BOARD)
    N = len(obj)
    Xw = np.matmul(obj[None], rodrigues_to_matrix(boards[:, :3]).transpose(0, 2, 1)) + boards[:, None, 3:]
    Xc = np.matmul(rodrigues_to_matrix(cams[:, :3]), Xw.reshape(-1, 3).T) + cams[:, 3:6, None]  # (V, 3, F·N)
    Xc = Xc[obs.cam, :, obs.frame * N + obs.corner]  # (M, 3)
    xy = Xc[:, :2] / Xc[:, 2:3]
    c = cams[obs.cam]
    xy = distort_normalized(xy, c[:, 10:15])
    return np.stack([c[:, 6] * xy[:, 0] + c[:, 8], c[:, 7] * xy[:, 1] + c[:, 9]], -1)


def project_per_observation(x: np.ndarray, V: int, F: int, obs: Observations, obj: np.ndarray) -> np.ndarray:
    """`project` written per observation (a 3 × 3 product each): the reference the tests check it against."""
    cams = x[:V * N_CAM].reshape(V, N_CAM)
    boards = x[V * N_CAM:].reshape(F, N_BOARD)
    Rc = rodrigues_to_matrix(cams[:, :3])[obs.cam]
    Rb = rodrigues_to_matrix(boards[:, :3])[obs.frame]
    Xw = np.einsum("mij,mj->mi", Rb, obj[obs.corner]) + boards[obs.frame, 3:]
    Xc = np.einsum("mij,mj->mi", Rc, Xw) + cams[obs.cam, 3:6]
    xy = distort_normalized(Xc[:, :2] / Xc[:, 2:3], cams[obs.cam, 10:15])
    c = cams[obs.cam]
    return np.stack([c[:, 6] * xy[:, 0] + c[:, 8], c[:, 7] * xy[:, 1] + c[:, 9]], -1)


def free_mask(V: int, F: int, fixed_cameras: tuple[int, ...], refine_intrinsics: bool, fix_k3: bool,
              posed: np.ndarray, used_cameras: np.ndarray) -> np.ndarray:
    """Which parameters the solver moves: (V·15 + F·6,) bool."""
    cam = np.zeros((V, N_CAM), bool)
    cam[:, POSE] = True
    if refine_intrinsics:
        cam[:, 6:15] = True
        cam[:, K3] = not fix_k3
    cam[list(fixed_cameras), POSE] = False
    cam[~used_cameras] = False
    board = np.repeat(posed[:, None], N_BOARD, axis=1)
    return np.concatenate([cam.ravel(), board.ravel()])


def jacobian_sparsity(obs: Observations, V: int, F: int, free: np.ndarray) -> sp.csr_matrix:
    """(2M, free params) structure: each residual pair depends on its camera's and its board pose's parameters."""
    M = len(obs)
    rows = np.repeat(np.arange(2 * M), N_CAM + N_BOARD)
    cam_cols = obs.cam[:, None] * N_CAM + np.arange(N_CAM)
    board_cols = V * N_CAM + obs.frame[:, None] * N_BOARD + np.arange(N_BOARD)
    cols = np.repeat(np.concatenate([cam_cols, board_cols], 1), 2, axis=0).ravel()
    full = sp.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(2 * M, V * N_CAM + F * N_BOARD))
    return full[:, np.flatnonzero(free)]


@dataclass
class BundleResult:
    state: RigState
    inliers: np.ndarray            # (M,) bool over the observations given
    errors: np.ndarray             # (M,) px reprojection error of every observation at the solution
    rounds: int
    nfev: int
    seconds: float
    history: list[dict] = field(default_factory=list)


def bundle_adjust(init: RigState, obs: Observations, obj: np.ndarray, refine_intrinsics: bool = True,
                  fix_k3: bool = True, fixed_cameras: tuple[int, ...] = (0,), loss: str = "soft_l1",
                  f_scale: float = 1.0, outlier_factor: float = 5.0, min_threshold: float = 1.0,
                  max_rounds: int = 4, max_nfev: int = 100) -> BundleResult:
    """Refine `init` on `obs`; after each solve, observations with an error above
    max(`outlier_factor` × median error, `min_threshold`) px are dropped and the rest solved again, until fewer
    than `STABLE_FRACTION` of the observations change sides."""
    t0 = time.perf_counter()
    V, F = len(init.K), len(init.Rb)
    x = pack(init)
    inliers = np.ones(len(obs), bool)
    nfev, history = 0, []
    for rnd in range(1, max_rounds + 1):
        sub = obs.subset(inliers)
        posed = np.bincount(sub.frame, minlength=F) > 0
        used = np.bincount(sub.cam, minlength=V) > 0
        free = free_mask(V, F, fixed_cameras, refine_intrinsics, fix_k3, posed, used)
        x = _solve(x, free, sub, obj, V, F, loss, f_scale, max_nfev)
        nfev += x[1]
        x = x[0]
        errors = pixel_distance(project(x, V, F, obs, obj), obs.uv)  # NaN: a corner on a camera's plane
        # NaN-aware: one corner without a projection must not make the threshold NaN and drop every corner
        threshold = max(outlier_factor * float(np.nanmedian(errors[inliers])), min_threshold)
        new = np.isfinite(errors) & (errors <= threshold)
        history.append({"round": rnd, "observations": int(inliers.sum()),
                        "rms": float(np.sqrt(np.nanmean(errors[inliers] ** 2))), "threshold": threshold})
        settled = np.sum(new != inliers) <= STABLE_FRACTION * len(obs)
        inliers = new
        if settled:
            break
    return BundleResult(unpack(x, V, F), inliers, errors, rnd, nfev, time.perf_counter() - t0, history)


def block_jacobians(x: np.ndarray, V: int, F: int, obs: Observations, obj: np.ndarray, h: float = 1e-6
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Forward differences of the residuals (M, 2) with respect to each observation's own camera (M, 2, 15) and
    board pose (M, 2, 6): one evaluation per parameter slot, every camera (board) perturbed at once, since no
    residual depends on two of them."""
    base = project(x, V, F, obs, obj)
    cams = x[:V * N_CAM].reshape(V, N_CAM)
    Jc = np.empty((len(obs), 2, N_CAM))
    Jb = np.empty((len(obs), 2, N_BOARD))
    for k in range(N_CAM):
        step = h * np.maximum(1.0, np.abs(cams[:, k]))
        xp = x.copy()
        xp[k:V * N_CAM:N_CAM] += step
        Jc[:, :, k] = (project(xp, V, F, obs, obj) - base) / step[obs.cam, None]
    boards = x[V * N_CAM:].reshape(F, N_BOARD)
    for k in range(N_BOARD):
        step = h * np.maximum(1.0, np.abs(boards[:, k]))
        xp = x.copy()
        xp[V * N_CAM + k::N_BOARD] += step
        Jb[:, :, k] = (project(xp, V, F, obs, obj) - base) / step[obs.frame, None]
    return Jc, Jb


def block_preconditioner(x: np.ndarray, free: np.ndarray, V: int, F: int, obs: Observations, obj: np.ndarray
                         ) -> sp.csr_matrix:
    """T (n_free, n_free), block diagonal per camera and per board pose, with (J T)ᵀ(J T) = I on each block:
    solving for z in x = x0 + T z makes the problem well conditioned within blocks (focal against distance,
    the distortion terms), which LSMR inside the trust region otherwise converges on very slowly."""
    Jc, Jb = block_jacobians(x, V, F, obs, obj)
    Hc = np.zeros((V, N_CAM, N_CAM))
    np.add.at(Hc, obs.cam, np.einsum("mri,mrj->mij", Jc, Jc))
    Hb = np.zeros((F, N_BOARD, N_BOARD))
    np.add.at(Hb, obs.frame, np.einsum("mri,mrj->mij", Jb, Jb))
    blocks = []
    for H, n, count in ((Hc, N_CAM, V), (Hb, N_BOARD, F)):
        offset = 0 if n == N_CAM else V * N_CAM
        for b in range(count):
            cols = offset + b * n + np.flatnonzero(free[offset + b * n: offset + (b + 1) * n])
            if not len(cols):
                continue
            sub = H[b][np.ix_(cols - offset - b * n, cols - offset - b * n)]
            sub = sub + np.eye(len(cols)) * (1e-9 * np.trace(sub) / len(cols) + 1e-12)
            blocks.append(np.linalg.inv(np.linalg.cholesky(sub)).T)  # L⁻ᵀ
    return sp.block_diag(blocks, format="csr")


def _solve(x0, free, obs, obj, V, F, loss, f_scale, max_nfev) -> tuple[np.ndarray, int]:
    """Solve for the free parameters in preconditioned coordinates z (x = x0 + T z)."""
    full = x0.copy()
    idx = np.flatnonzero(free)
    T = block_preconditioner(x0, free, V, F, obs, obj)
    base = x0[idx]

    def residuals(z):
        full[idx] = base + T @ z
        return (project(full, V, F, obs, obj) - obs.uv).ravel()

    res = least_squares(residuals, np.zeros(len(idx)), jac_sparsity=jacobian_sparsity(obs, V, F, free),
                        method="trf", loss=loss, f_scale=f_scale, tr_solver="lsmr", ftol=1e-7, xtol=1e-8,
                        gtol=1e-10, max_nfev=max_nfev, verbose=VERBOSE)
    out = x0.copy()
    out[idx] = base + T @ res.x
    return out, int(res.nfev)
