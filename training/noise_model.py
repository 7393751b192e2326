"""The keypoint noise model of the synthetic observations, fitted to measured BlazePose output.

What can be measured on real video without ground truth (``measure``):

* *static jitter vs box size*: a still image repeated as a video (at several scales) — every pixel
  of motion is the network's own jitter; its std against the person's box side gives ``static_jitter``
  (px per px of box side);
* *jitter correlation*: the lag-one autocorrelation rho of the still runs (BlazePose's tracking loop
  feeds each frame's landmarks into the next crop, so its jitter is correlated);
* *dynamic jitter*: on a real clip (tennis.mp4), on the hip and leg landmarks (they move least in a
  serve), the residual of a cubic Savitzky-Golay fit over 9 frames removes smooth motion; its robust
  variance over what that residual keeps of AR(1) noise of this rho gives the jitter's std s (an upper
  bound: fast true motion leaks in). The residual spectrum is plotted against the synthetic one;
* *confidence histogram* of the 19 site landmarks (quantiles, sampled by inverse CDF);
* *dropout* (frames without a person) and *left/right swaps* (frames where swapping the legs' labels
  brings them closer to the previous frame than keeping them);
* *world landmark jitter* (metres), the same residual on BlazePose's world landmarks.

``NoiseModel`` stores the fitted values and the floors actually used in training (a rate measured as 0
on one clip is not evidence of 0: the floors are documented beside each field).  The model is TOML
(``training/configs/noise.toml``); ``physhmr train noise-model`` refits it and writes the real-vs-synthetic
PNG.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.tomlconfig import merge_into, read_toml

CONFIG_PATH = Path(__file__).resolve().parent / "configs" / "noise.toml"
SITES = sk.SITE_BLAZEPOSE  # the 19 BlazePose landmarks the humanoid carries


@dataclass
class NoiseModel:
    """Per-keypoint noise of synthetic BlazePose output. Pixel quantities scale with the box side."""

    static_jitter: float = 0.002
    """Std of a still person's keypoints, px per px of box side (measured on repeated stills)."""
    dynamic_jitter: float = 0.006
    """Std of the AR(1) keypoint jitter in motion, px per px of box side (measured, an upper bound)."""
    jitter_speed_ref: float = 0.5
    """Speed (box sides per second) at which the jitter reaches ``dynamic_jitter`` (from ``static_jitter`` when
    still); chosen, not measured."""
    jitter_rho: float = 0.5
    """Lag-one correlation of the AR(1) jitter (fitted to the residual spectrum)."""
    world_jitter: float = 0.01
    """Std of the world landmarks' AR(1) jitter, metres."""
    world_scale_range: float = 0.1
    """BlazePose's size of the person is off by a factor in 1 ± this (per stream)."""
    world_tilt_deg: float = 3.0
    """Std of a per-stream rotation bias of the world landmarks (their pitch is approximate), degrees."""
    confidence_quantiles: list = field(default_factory=lambda: list(np.linspace(0.3, 1.0, 21)))
    """21 quantiles (0, 5, ..., 100 %) of the 19 sites' visibility on real video."""
    confidence_rho: float = 0.95
    """Lag-one correlation of a site's confidence over frames (low confidence persists)."""
    occluded_confidence_max: float = 0.6
    """Self-occluded sites draw their confidence from the quantiles below this value."""
    occluded_jitter_factor: float = 3.0
    """Self-occluded sites jitter this much more."""
    dropout_rate: float = 0.01
    """Probability a frame has no person (measured 0 on tennis.mp4; floor 1 %)."""
    dropout_mean_frames: float = 4.0
    """Mean length of a dropout run, frames."""
    swap_rate: float = 0.005
    """Probability per frame that a left/right swap of the legs or arms starts (floor 0.5 %)."""
    swap_mean_frames: float = 5.0
    """Mean length of a swap, frames."""
    outlier_rate: float = 0.01
    """Probability per site and frame of an outlier (paper §4.2 perturbation)."""
    outlier_scale: float = 0.15
    """Outlier displacement std, box sides."""
    mask_rate: float = 0.03
    """Probability per site and frame of random masking (confidence 0; paper §4.2)."""
    measured: dict = field(default_factory=dict)
    """The raw measurements the fit came from (for the record)."""

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> "NoiseModel":
        m = merge_into(cls(), read_toml(path, "noise", what="noise model"), f"{path}: noise")
        m.validate(str(path))
        return m

    def validate(self, where: str = "NoiseModel") -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and (not math.isfinite(v) or v < 0):
                raise ValueError(f"{where}: noise.{f.name} must be a finite number >= 0, got {v}")
        q = np.asarray(self.confidence_quantiles, float)
        if q.shape != (21,) or np.any(np.diff(q) < 0) or q.min() < 0 or q.max() > 1:
            raise ValueError(f"{where}: noise.confidence_quantiles must be 21 non-decreasing values in [0, 1]")
        if not 0 <= self.jitter_rho < 1:
            raise ValueError(f"{where}: noise.jitter_rho must be in [0, 1), got {self.jitter_rho}")

    def save(self, path: str | Path = CONFIG_PATH) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        lines = ["# Keypoint noise model of the synthetic observations (training/noise_model.py).",
                 "# Fitted by `physhmr train noise-model` on BlazePose output of ../shared/video.", "[noise]"]
        for f in dataclasses.fields(self):
            if f.name == "measured":
                continue
            v = getattr(self, f.name)
            lines.append(f"{f.name} = [{', '.join(f'{x:.4f}' for x in v)}]" if isinstance(v, list)
                         else f"{f.name} = {float(v):.6g}")
        lines.append("[noise.measured]")
        for k, v in sorted(self.measured.items()):
            lines.append(f"{k} = {float(v):.6g}")
        path.write_text("\n".join(lines) + "\n")
        return path

    def sample_confidence(self, rng: np.random.Generator, shape, occluded: np.ndarray | None = None) -> np.ndarray:
        """Confidences (T, S) by inverse CDF of the measured quantiles, the uniform variate slowly varying
        in time (a Gaussian AR(1), rho ``confidence_rho``, through its CDF): a site's confidence stays low
        for a while, as BlazePose's does, while the histogram stays the measured one. Occluded sites draw
        from the part of the distribution below ``occluded_confidence_max``."""
        q = np.asarray(self.confidence_quantiles, float)
        grid = np.linspace(0.0, 1.0, len(q))
        u = _normal_cdf(ar1(rng, tuple(shape), self.confidence_rho))
        c = np.interp(u, grid, q)
        if occluded is not None and occluded.any():
            u_max = float(np.interp(self.occluded_confidence_max, q, grid)) if q[0] < self.occluded_confidence_max else 0.2
            c_occ = np.minimum(np.interp(u * max(u_max, 0.05), grid, q), self.occluded_confidence_max)
            c = np.where(occluded, c_occ, c)
        return c


def _normal_cdf(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.vectorize(math.erf, otypes=[float])(np.asarray(x) / math.sqrt(2.0)))


def robust_std(x: np.ndarray) -> np.ndarray:
    """1.4826 x the median absolute deviation along axis 0 (outliers do not count)."""
    return 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)


def ar1(rng: np.random.Generator, shape: tuple, rho: float) -> np.ndarray:
    """Unit-variance AR(1) noise along axis 0 of ``shape``."""
    e = rng.normal(size=shape)
    out = np.empty(shape)
    out[0] = e[0]
    s = math.sqrt(1.0 - rho * rho)
    for t in range(1, shape[0]):
        out[t] = rho * out[t - 1] + s * e[t]
    return out


def residual(x: np.ndarray) -> np.ndarray:
    """High-pass residual r_t = x_t - (x_{t-1} + x_{t+1}) / 2 along axis 0."""
    return x[1:-1] - 0.5 * (x[:-2] + x[2:])


def sg_residual(x: np.ndarray, half: int = 4) -> np.ndarray:
    """x minus its cubic Savitzky-Golay fit over 2 half + 1 frames (valid part), along axis 0: smooth
    motion (up to a cubic) leaves nothing, jitter leaves most of itself."""
    n = 2 * half + 1
    t = np.arange(-half, half + 1, dtype=float)
    A = np.stack([t ** k for k in range(4)], 1)
    h = (A @ np.linalg.pinv(A))[half]  # centre row: the SG smoothing weights
    x = np.asarray(x, float)
    sm = sum(h[k] * x[k:len(x) - n + 1 + k] for k in range(n))
    return x[half:len(x) - half] - sm


def _sg_factor(rho: float, seed: int = 0) -> float:
    """var(sg_residual(AR(1) of unit variance, rho))."""
    x = ar1(np.random.default_rng(seed), (4000, 8), rho)
    return float(sg_residual(x).var())


def residual_spectrum(x: np.ndarray, n: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Mean power spectrum (Welch, segments of n frames) of the residual of (T, ...) signals, frequencies in Hz at 30 fps."""
    r = residual(np.asarray(x, float)).reshape(len(x) - 2, -1)
    r = r - r.mean(0)
    segs = [r[i:i + n] for i in range(0, len(r) - n + 1, n // 2)]
    if not segs:
        raise ValueError(f"residual_spectrum: need at least {n + 2} frames, got {len(x)}")
    win = np.hanning(n)[:, None]
    p = np.mean([np.abs(np.fft.rfft(s * win, axis=0)) ** 2 for s in segs], axis=0).mean(-1)
    return np.fft.rfftfreq(n, 1 / 30.0), p


def fit_rho(spec: np.ndarray, n: int = 32, seed: int = 0, min_hz: float = 5.0) -> float:
    """The AR(1) coefficient whose residual spectrum shape above ``min_hz`` best matches ``spec``."""
    rng = np.random.default_rng(seed)
    best, best_d = 0.0, math.inf
    f = np.fft.rfftfreq(n, 1 / 30.0)
    hi = f >= min_hz  # above the body's own motion
    target = np.log(spec[hi] / spec[hi].mean())
    for rho in np.linspace(0.0, 0.95, 20):
        x = ar1(rng, (600, 40), float(rho))
        _, p = residual_spectrum(x, n)
        d = float(((np.log(p[hi] / p[hi].mean()) - target) ** 2).mean())
        if d < best_d:
            best, best_d = float(rho), d
    return best


def swap_frames(px: np.ndarray, found: np.ndarray) -> np.ndarray:
    """(T,) bool: frames where the legs' left/right labels look swapped relative to the previous frame."""
    L = [sk.SITE_INDEX[n] for n in ("left_hip", "left_knee", "left_ankle")]
    R = [sk.SITE_INDEX[n] for n in ("right_hip", "right_knee", "right_ankle")]
    p = px[:, SITES]
    out = np.zeros(len(px), bool)
    for t in range(1, len(px)):
        if not (found[t] and found[t - 1]):
            continue
        keep = np.linalg.norm(p[t, L] - p[t - 1, L], axis=-1).sum() + np.linalg.norm(p[t, R] - p[t - 1, R], axis=-1).sum()
        swap = np.linalg.norm(p[t, L] - p[t - 1, R], axis=-1).sum() + np.linalg.norm(p[t, R] - p[t - 1, L], axis=-1).sum()
        out[t] = swap < 0.5 * keep
    return out


@dataclass
class Measurements:
    """BlazePose output gathered for the fit."""

    video_px: np.ndarray  # (T, 33, 2)
    video_world: np.ndarray  # (T, 33, 3)
    video_conf: np.ndarray  # (T, 33)
    video_found: np.ndarray  # (T,)
    video_box: np.ndarray  # (T, 4)
    static_side: np.ndarray  # (S,) box side per still run
    static_std: np.ndarray  # (S,) keypoint std per still run (px)
    static_rho: np.ndarray  # (S,) lag-one autocorrelation of the keypoints in each still run

    def save(self, path: str | Path) -> None:
        np.savez(path, **dataclasses.asdict(self))

    @classmethod
    def load(cls, path: str | Path) -> "Measurements":
        z = np.load(path)
        return cls(**{f.name: z[f.name] for f in dataclasses.fields(cls)})


def measure(video: Path, stills: list[Path], scales=(0.5, 0.75, 1.0), repeats: int = 40,
            threads: int = 1, max_frames: int | None = None) -> Measurements:
    """Run BlazePose on the video and on each still (rescaled, repeated) and collect the statistics' inputs."""
    import cv2
    from tqdm import tqdm

    from physhmr.runtime.pose import PoseConfig, PoseEstimator
    from physhmr.runtime.sources import VideoFileSource

    pe = PoseEstimator(PoseConfig(threads=threads))
    px, world, conf, found, box = [], [], [], [], []
    for i, f in enumerate(tqdm(VideoFileSource(video), desc=f"BlazePose {video.name}", unit="frame")):
        if max_frames and i >= max_frames:
            break
        r = pe.process(f.image, f.timestamp)
        px.append(r.landmarks_px), world.append(r.world), conf.append(r.confidence), found.append(r.found)
        box.append(r.box)
    sides, stds, rhos = [], [], []
    for path in stills:
        img0 = cv2.imread(str(path))
        if img0 is None:
            raise FileNotFoundError(f"cannot read image {path}")
        for s in scales:
            img = cv2.resize(img0, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            pe.reset()
            rs = [pe.process(img, k / 30.0) for k in range(repeats)]
            rs = [r for r in rs[3:] if r.found]  # after the ROI settles
            if len(rs) < 5:
                continue
            p = np.array([r.landmarks_px[SITES] for r in rs])
            c = np.array([r.confidence[SITES] for r in rs]).mean(0)
            sd = robust_std(p).mean(-1)[c > 0.5]
            dev = (p - p.mean(0))[:, c > 0.5].reshape(len(p), -1)
            rhos.append(float((dev[1:] * dev[:-1]).sum() / max((dev * dev).sum(), 1e-12)))
            b = np.array([r.box for r in rs]).mean(0)
            sides.append(max(b[2] - b[0], b[3] - b[1]))
            stds.append(float(sd.mean()))
    return Measurements(np.array(px), np.array(world), np.array(conf), np.array(found), np.array(box),
                        np.array(sides), np.array(stds), np.array(rhos))


def fit(m: Measurements, base: NoiseModel | None = None) -> NoiseModel:
    """Fit the noise model's measurable fields to the measurements (others keep ``base``'s values)."""
    nm = dataclasses.replace(base or NoiseModel())
    meas = {}
    if len(m.static_side):
        a = float((m.static_side * m.static_std).sum() / (m.static_side ** 2).sum())  # std = a * side
        nm.static_jitter = a
        meas["static_jitter_px_per_side"] = a
        meas["static_runs"] = len(m.static_side)
    ok = m.video_found.astype(bool)
    run = _longest_run(ok)
    px = m.video_px[run][:, SITES]
    side = np.maximum(m.video_box[run, 2] - m.video_box[run, 0], m.video_box[run, 3] - m.video_box[run, 1])
    conf = m.video_conf[run][:, SITES]
    # the legs and hips: in a serve they move least, so their residual is mostly the network's jitter
    legs = np.array([any(k in n for k in ("hip", "knee", "ankle", "heel", "foot")) for n in sk.SITE_NAMES])
    good = (conf.mean(0) > 0.5) & legs
    # the jitter's correlation: measured on the repeated stills (the tracking loop feeds each frame's
    # landmarks into the next ROI); the motion of a real clip would bias a fit there
    rho = float(np.clip(np.median(m.static_rho), 0.0, 0.95)) if len(m.static_rho) else 0.5
    # jitter: the residual of a cubic fit over 9 frames (smooth motion removed), robust variance
    # (median of chi2_1 = 0.4549), divided by what that residual keeps of AR(1) noise of this rho
    fac = _sg_factor(rho)
    r = sg_residual(px[:, good] / side[:, None, None])
    var_r = float(np.median(r.reshape(-1) ** 2) / 0.4549)
    nm.jitter_rho = rho
    nm.dynamic_jitter = math.sqrt(var_r / fac)
    rw = sg_residual(m.video_world[run][:, SITES][:, good])
    var_w = float(np.median(rw.reshape(-1) ** 2) / 0.4549)
    nm.world_jitter = math.sqrt(var_w / fac)
    nm.confidence_quantiles = [float(x) for x in np.quantile(m.video_conf[ok][:, SITES].reshape(-1), np.linspace(0, 1, 21))]
    drop = 1.0 - ok.mean()
    swaps = swap_frames(m.video_px, ok)
    meas.update(dynamic_jitter_px_per_side=nm.dynamic_jitter, jitter_rho=rho, world_jitter_m=nm.world_jitter,
                dropout_rate=drop, swap_rate=float(swaps.mean()), video_frames=len(ok))
    nm.dropout_rate = max(drop, 0.01)
    nm.swap_rate = max(float(swaps.mean()), 0.005)
    nm.measured = meas
    nm.validate()
    return nm


def _longest_run(ok: np.ndarray) -> slice:
    best, start, bs = 0, None, 0
    for i, v in enumerate(list(ok) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start > best:
                best, bs = i - start, start
            start = None
    if best < 40:
        raise ValueError(f"noise fit: the video's longest run with a person is {best} frames, need 40")
    return slice(bs, bs + best)


def plot_real_vs_synthetic(m: Measurements, synth: Measurements, path: str | Path) -> Path:
    """Four panels: static jitter vs box side, confidence histograms, residual spectra, per-frame residual."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    ax[0].scatter(m.static_side, m.static_std, label="real (repeated stills)")
    ax[0].scatter(synth.static_side, synth.static_std, marker="x", label="synthetic")
    ax[0].set_xlabel("box side (px)"), ax[0].set_ylabel("static keypoint std (px)"), ax[0].legend()
    ax[0].set_title("static jitter vs box size")
    bins = np.linspace(0, 1, 26)
    for mm, lab in ((m, "real (tennis.mp4)"), (synth, "synthetic")):
        ok = mm.video_found.astype(bool)
        ax[1].hist(mm.video_conf[ok][:, SITES].reshape(-1), bins, alpha=0.5, density=True, label=lab)
    ax[1].set_xlabel("visibility"), ax[1].set_title("confidence of the 19 sites"), ax[1].legend()
    for mm, lab in ((m, "real"), (synth, "synthetic")):
        run = _longest_run(mm.video_found.astype(bool))
        b = mm.video_box[run]
        side = np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
        f, p = residual_spectrum(mm.video_px[run][:, SITES] / side[:, None, None])
        ax[2].semilogy(f, p, label=lab)
    ax[2].set_xlabel("Hz"), ax[2].set_ylabel("power (box-normalised)"), ax[2].legend()
    ax[2].set_title("high-pass residual spectrum")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def synthetic_measurements(nm: NoiseModel, real: Measurements, rng: np.random.Generator) -> Measurements:
    """The same statistics' inputs from synthetic streams through ``training.synthetic.apply_noise``:
    standing still at the real stills' box sides, and a procedural motion at the real video's box size."""
    from physhmr.runtime import synthetic_view as sv
    from physhmr.sim import procedural

    from .synthetic import apply_noise

    size = (812, 720)
    K = sv.intrinsics_matrix(size[0], size[1], 60.0)

    def at_side(clip, side_px):
        h = float(clip.site_pos[..., 2].max() - clip.site_pos[..., 2].min())
        d = K[0, 0] * h / side_px  # distance that makes the body ``side_px`` tall
        c = clip.root_pos[:, :2].mean(0)
        T = sv.camera_from_placement(d, 1.0, 0.3, 0.0, c)
        v = sv.view_sites(clip.site_pos, K, T, size)
        occ = np.zeros(v.in_view[:, SITES].shape, bool)
        return apply_noise(v, occ, rng, nm, size)

    sides, stds, rhos = [], [], []
    stand = procedural.stand(1.5)
    for s in (real.static_side if len(real.static_side) else [300.0]):
        px, conf, _, found = at_side(stand, float(s))
        p = px[:, SITES]
        b = np.concatenate([p.min(1), p.max(1)], -1).mean(0)
        sides.append(max(b[2] - b[0], b[3] - b[1]))
        stds.append(float(robust_std(p).mean()))
        dev = (p - p.mean(0)).reshape(len(p), -1)
        rhos.append(float((dev[1:] * dev[:-1]).sum() / (dev * dev).sum()))
    ok = real.video_found.astype(bool)
    b = real.video_box[ok]
    side = float(np.median(np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])))
    clip = procedural.wave(len(real.video_found) / 30.0)
    px, conf, world, found = at_side(clip, side)
    box = np.concatenate([px.min(1), px.max(1)], -1)
    return Measurements(px, world, conf, found, box, np.array(sides), np.array(stds), np.array(rhos))
