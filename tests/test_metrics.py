"""sim/metrics.py on hand-made trajectories with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from physhmr.sim import metrics as M


def _static(T=10, J=24, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(0, 0.3, (J, 3))
    base[:, 2] += 1.0
    return np.repeat(base[None], T, 0)


def test_mpjpe_root_aligned_and_global():
    gt = _static()
    pred = gt.copy()
    pred[:, 5] += [0.0, 0.0, 0.024]  # one of 24 joints 24 mm off -> 1 mm mean
    assert M.mpjpe(pred, gt) == pytest.approx(1.0)
    shifted = gt + [1.0, 2.0, 0.0]  # a translation: no root-aligned error, a global one
    assert M.mpjpe(shifted, gt) == pytest.approx(0.0, abs=1e-9)
    assert M.per_frame_global_error(shifted, gt).mean() == pytest.approx(1000 * np.sqrt(5.0))


def test_pa_mpjpe_removes_a_similarity_per_frame():
    gt = _static()
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    pred = 1.3 * gt @ R.T + [0.5, -1.0, 2.0]
    assert M.pa_mpjpe(pred, gt) == pytest.approx(0.0, abs=1e-6)
    assert M.mpjpe(pred, gt) > 10.0
    # per-frame different similarities: PA still zero, WA (one similarity per clip) is not
    pred2 = pred.copy()
    pred2[5:] = gt[5:] * 0.8
    assert M.pa_mpjpe(pred2, gt) == pytest.approx(0.0, abs=1e-6)
    assert M.wa_mpjpe(pred, gt) == pytest.approx(0.0, abs=1e-6)
    assert M.wa_mpjpe(pred2, gt) > 10.0


def test_acc_and_vel_errors_known_values():
    T, fps = 10, 30.0
    gt = _static(T)
    pred = gt.copy()
    pred[4, 7, 0] += 0.003  # a 3 mm spike on one joint at one frame
    # root-aligned: only joint 7 moves; second differences at t=2,3,4 -> +3, -6, +3 mm (frames 3..5)
    # mean over (T-2)=8 frames x 24 joints of |a| = (3 + 6 + 3) mm / (8 * 24), in m * fps^2
    assert M.accel_error(pred, gt, fps) == pytest.approx(0.012 / (8 * 24) * fps ** 2)
    # first differences: +3 at t=3->4, -3 at 4->5 -> (3 + 3) / (9 * 24) mm/frame
    assert M.vel_error(pred, gt) == pytest.approx(6.0 / (9 * 24))


def test_foot_sliding_on_ground_truth_contacts():
    T = 11
    gt = _static(T)
    gt[:, list(M.FOOT_JOINTS), 2] = 0.02  # feet on the floor, still: all contact
    pred = gt.copy()
    pred[:, 3, 0] += 0.002 * np.arange(T)  # the left ankle slides 2 mm/frame
    c = M.contact_mask(gt[:, list(M.FOOT_JOINTS)])
    assert c.all()
    # 4 feet on every contact frame, one slides 2 mm/frame: mean 0.5 mm/frame
    assert M.clip_metrics(pred, gt, 30.0)["fs"] == pytest.approx(0.5)
    # raised feet are not in contact
    gt2 = gt.copy()
    gt2[:, list(M.FOOT_JOINTS), 2] = 0.2
    assert M.foot_sliding(pred[:, list(M.FOOT_JOINTS)], M.contact_mask(gt2[:, list(M.FOOT_JOINTS)])) == 0.0


def test_foot_height_variance_and_penetration():
    T = 8
    j = _static(T)
    low = np.array([0.00, 0.01, -0.02, 0.03, 0.5, 0.6, 0.7, 0.8])  # lowest foot height per frame
    j[:, list(M.FOOT_JOINTS), 2] = 1.0
    j[:, 4, 2] = low
    # lowest 25 % of 8 frames = 2 frames: -0.02, 0.00 -> variance of (-20, 0) mm = 100 mm^2
    assert M.foot_height_variance(j[:, list(M.FOOT_JOINTS)]) == pytest.approx(100.0)
    # below the floor: one frame, 20 mm deep
    assert M.penetration(j[:, list(M.FOOT_JOINTS)]) == pytest.approx(20.0)


def test_success_rates_both_thresholds():
    gt = _static(10)
    ok = gt.copy()
    ok[:, 1] += [0.0, 0.0, 0.24]  # PA error ~ < 10 mm
    assert M.success_pa(ok, gt) and M.success_pa_every_frame(ok, gt)
    bad_frame = gt.copy()
    rng = np.random.default_rng(3)
    bad_frame[3] += rng.normal(0, 0.2, bad_frame[3].shape)  # one wild frame
    assert not M.success_pa_every_frame(bad_frame, gt)
    assert M.success_pa(bad_frame, gt)  # the clip mean stays under 100 mm
    assert not M.success_pa(gt + rng.normal(0, 0.2, gt.shape), gt)


def test_ground_truth_row_is_zero_and_mocap_values():
    T = 30
    gt = _static(T)
    gt[:, list(M.FOOT_JOINTS), 2] = np.linspace(0.0, 0.1, T)[:, None]
    m = M.clip_metrics(gt, gt, 30.0)
    for k in ("pa_mpjpe", "wa_mpjpe", "mpjpe", "acc", "vel", "fs"):
        assert m[k] == pytest.approx(0.0, abs=1e-6), k
    assert m["hv"] == pytest.approx(M.foot_height_variance(gt[:, list(M.FOOT_JOINTS)]))
    assert m["success_pa100"] and m["success_pa50_all"]


def test_plausibility_and_reprojection():
    T = 12
    j = _static(T)
    j[:, list(M.FOOT_JOINTS), 2] = 0.01
    p = M.plausibility(j, 30.0)
    assert p["fs"] == 0.0 and p["penetration"] == 0.0 and p["jitter"] == pytest.approx(0.0)
    px = np.zeros((5, 2))
    det = px + [3.0, 4.0]
    assert M.reprojection_error(px, det, np.array([1, 1, 1, 1, 0.1])) == pytest.approx(5.0)


def test_shape_errors_name_shapes():
    with pytest.raises(ValueError, match=r"\(T, J, 3\)"):
        M.mpjpe(np.zeros((3, 24, 3)), np.zeros((3, 23, 3)))
