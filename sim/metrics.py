"""Motion-quality metrics (DESIGN.md "Metrics", the paper's Table 1). One implementation, used by
training evaluation, the benchmark harness and the runtime's live plausibility meter.

Conventions: joints are (T, J, 3) arrays in metres, Z-up, at ``fps`` frames per second.
Position errors are returned in millimetres; ACC in m/s² (second differences in metres × fps²,
GVHMR's convention); VEL in mm/frame; FS in mm/frame; HV in mm² (labelled so in reports).
"""

from __future__ import annotations

import numpy as np

ROOT = 0


def _check(pred, gt):
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"metrics: pred {pred.shape} and gt {gt.shape} must both be (T, J, 3)")
    return pred, gt


def root_align(x: np.ndarray, root: int = ROOT) -> np.ndarray:
    return x - x[:, root:root + 1]


def per_frame_mpjpe(pred, gt, root: int = ROOT) -> np.ndarray:
    """Root-aligned mean per-joint position error per frame, mm (T,)."""
    pred, gt = _check(pred, gt)
    return 1000.0 * np.linalg.norm(root_align(pred, root) - root_align(gt, root), axis=-1).mean(-1)


def per_frame_global_error(pred, gt) -> np.ndarray:
    """Mean per-joint position error in world coordinates, mm (T,)."""
    pred, gt = _check(pred, gt)
    return 1000.0 * np.linalg.norm(pred - gt, axis=-1).mean(-1)


def mpjpe(pred, gt, root: int = ROOT) -> float:
    return float(per_frame_mpjpe(pred, gt, root).mean())


def similarity_transform(src: np.ndarray, dst: np.ndarray):
    """Least-squares s, R, t with dst ≈ s R src + t (Umeyama), src/dst (N, 3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var = (xs ** 2).sum() / len(src)
    cov = xd.T @ xs / len(src)
    u, sig, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[-1] = -1.0
    r = u @ np.diag(d) @ vt
    s = float((sig * d).sum() / var) if var > 1e-12 else 1.0
    t = mu_d - s * r @ mu_s
    return s, r, t


def per_frame_pa_mpjpe(pred, gt) -> np.ndarray:
    """Per-frame Procrustes-aligned (similarity) MPJPE, mm (T,)."""
    pred, gt = _check(pred, gt)
    out = np.empty(len(pred))
    for i in range(len(pred)):
        s, r, t = similarity_transform(pred[i], gt[i])
        out[i] = 1000.0 * np.linalg.norm((s * (r @ pred[i].T)).T + t - gt[i], axis=-1).mean()
    return out


def pa_mpjpe(pred, gt) -> float:
    return float(per_frame_pa_mpjpe(pred, gt).mean())


def wa_mpjpe(pred, gt) -> float:
    """World-aligned MPJPE: one similarity fitted on all joints of the whole clip, mm."""
    pred, gt = _check(pred, gt)
    s, r, t = similarity_transform(pred.reshape(-1, 3), gt.reshape(-1, 3))
    al = (s * (r @ pred.reshape(-1, 3).T)).T + t
    return float(1000.0 * np.linalg.norm(al - gt.reshape(-1, 3), axis=-1).mean())


def accel_error(pred, gt, fps: float, root: int = ROOT) -> float:
    """Acceleration error of root-aligned joints, m/s² (second differences × fps²)."""
    pred, gt = _check(pred, gt)
    if len(pred) < 3:
        return float("nan")
    ap = np.diff(root_align(pred, root), 2, axis=0) * fps ** 2
    ag = np.diff(root_align(gt, root), 2, axis=0) * fps ** 2
    return float(np.linalg.norm(ap - ag, axis=-1).mean())


def vel_error(pred, gt, root: int = ROOT) -> float:
    """Velocity error of root-aligned joints, mm/frame."""
    pred, gt = _check(pred, gt)
    if len(pred) < 2:
        return float("nan")
    vp = np.diff(root_align(pred, root), axis=0)
    vg = np.diff(root_align(gt, root), axis=0)
    return float(1000.0 * np.linalg.norm(vp - vg, axis=-1).mean())


def contact_mask(gt_feet: np.ndarray, floor: float = 0.0, height: float = 0.05, speed: float = 0.01) -> np.ndarray:
    """Ground-truth foot contact (T, F): < ``height`` above the floor and moving < ``speed`` m/frame.

    The speed of frame t is measured from t to t + 1 (the last frame repeats the previous one).
    """
    gt_feet = np.asarray(gt_feet, np.float64)
    v = np.linalg.norm(np.diff(gt_feet, axis=0), axis=-1)
    v = np.concatenate([v, v[-1:]], axis=0) if len(v) else np.zeros(gt_feet.shape[:2])
    return (gt_feet[..., 2] - floor < height) & (v < speed)


def foot_sliding(pred_feet: np.ndarray, contact: np.ndarray) -> float:
    """Mean horizontal displacement (mm/frame) of predicted feet on ground-truth contact frames."""
    pred_feet = np.asarray(pred_feet, np.float64)
    if len(pred_feet) < 2:
        return float("nan")
    d = np.linalg.norm(np.diff(pred_feet[..., :2], axis=0), axis=-1)  # (T-1, F)
    m = contact[:-1]
    return float(1000.0 * d[m].mean()) if m.any() else 0.0


def foot_height_variance(pred_feet: np.ndarray, lowest_frac: float = 0.25) -> float:
    """Variance (mm²) of the lowest foot joint's height over the lowest 25 % of frames."""
    z = np.asarray(pred_feet, np.float64)[..., 2].min(axis=-1)
    k = max(1, int(np.ceil(lowest_frac * len(z))))
    low = np.sort(z)[:k]
    return float(np.var(low * 1000.0))


def penetration(pred_feet: np.ndarray, floor: float = 0.0) -> float:
    """Mean depth (mm) below the floor of the lowest foot joint, over frames where it is below."""
    z = np.asarray(pred_feet, np.float64)[..., 2].min(axis=-1) - floor
    below = z < 0
    return float(-1000.0 * z[below].mean()) if below.any() else 0.0


def clip_success(pred, gt, threshold_m: float = 0.5) -> bool:
    """Imitation success (PHC): the mean body error never exceeds ``threshold_m`` on any frame."""
    return bool(per_frame_global_error(pred, gt).max() <= threshold_m * 1000.0)
