"""Teacher evaluation: every clip run in full, no early termination, with the mean action.

A clip fails if its mean body error exceeds 0.5 m on any frame (PHC).  Reported: SR, MPJPE-G
(global, mm), MPJPE (root-relative, mm), ACC (m/s²), VEL (mm/frame), the share of clips in which the
humanoid fell (``ShadowSim.fallen`` on any frame), per content and overall.

``rest_at`` (seconds, optional) evaluates the recovery a runtime reset needs instead: each clip starts
that far in, at the reference pose at rest, lifted clear of the floor like a fall reset
(``ImitationEnv.start_at_rest``), and runs from there to its end (clips with under a second left are
skipped); ``rest_velocity`` u keeps u times the reference's velocities there (``env.rest_velocity``'s
curriculum: 1 is reference-state initialisation from that frame, lifted); ``rest_tilt`` (rad) tilts each
clip's start as a whole about its lowest point by a Gaussian angle of that std per horizontal axis, drawn
from the clip's name (``env.rest_tilt``: Kin's root tilt error; the same tilts for every policy evaluated).
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from physhmr.sim import metrics

from .config import EnvConfig, RewardConfig
from .imitation_env import ImitationEnv, reference_velocities, tilted_about_lowest
from .reference import ReferenceBank


@dataclass
class ClipResult:
    name: str
    content: str
    frames: int
    success: bool
    mpjpe_g: float
    mpjpe: float
    acc: float
    vel: float
    max_err_mm: float
    survived_s: float
    """Time until the mean body error first exceeds 0.5 m (the whole clip when it never does)."""
    fell: bool = False
    """The humanoid fell (head or pelvis low, ``ShadowSim.fallen``) on some frame."""


def rest_frame(bank: ReferenceBank, clip: int, rest_at: float | None, fps: float = 30.0) -> int:
    """First evaluated frame of ``clip``: 0, or ``rest_at`` seconds in (at most its last frame but one)."""
    if rest_at is None:
        return 0
    return int(min(round(rest_at * fps), bank.lengths[clip] - 2))


def start_tilt(name: str, std: float) -> np.ndarray:
    """The tilt (rad about world x, y) of clip ``name``'s evaluated start: Gaussian with ``std``, seeded by the
    name, so two policies meet the same tilts."""
    import zlib

    return np.random.default_rng(zlib.crc32(name.encode())).normal(0.0, std, 2)


def rollout_clips(bank: ReferenceBank, policy: Callable[[np.ndarray], np.ndarray], env_cfg: EnvConfig,
                  clip_ids: np.ndarray | None = None, batch: int = 64, progress: bool = True,
                  rest_at: float | None = None, rest_velocity: float = 0.0, causal_delay: int | None = None,
                  rest_tilt: float = 0.0):
    """Run each clip from its first frame (or, with ``rest_at``, from that time at rest, or keeping the
    share ``rest_velocity`` of the reference's velocities) to its last, the policy given the true reference
    at t + 1 or, with ``causal_delay`` d, the causal one (``ImitationEnv.causal_poses``: frame t - d
    extrapolated one tick, as Track has it);
    returns {clip: (sim body_pos (T', 24, 3), qpos (T', nq), fallen (T',))}, T' the frames run."""
    from tqdm import tqdm
    clip_ids = np.arange(bank.num_clips) if clip_ids is None else np.asarray(clip_ids)
    out = {}
    chunks = [clip_ids[i:i + batch] for i in range(0, len(clip_ids), batch)]
    total = sum(int(bank.lengths[c]) - rest_frame(bank, c, rest_at) for c in clip_ids)
    bar = tqdm(total=total, unit="frame", disable=not progress, desc="eval")
    for chunk in chunks:
        cfg = EnvConfig(**{**vars(env_cfg), "num_envs": len(chunk)})
        env = ImitationEnv(bank, cfg, RewardConfig(), seed=0, clip_ids=chunk)
        env.clip[:] = chunk
        first = np.array([rest_frame(bank, c, rest_at) for c in chunk], np.int64)
        env.frame[:] = first
        g = bank.index(env.clip, env.frame)
        env.sim.reset(None, bank.body_pos[g, 0], bank.body_quat[g, 0], bank.hinges[g],
                      root_linvel=bank.body_vel[g, 0], root_angvel=bank.body_angvel[g, 0], hinge_vel=bank.dof_vel[g])
        if rest_at is not None:
            pos = quat = None
            if rest_tilt > 0:
                tilt = np.array([start_tilt(bank.names[c], rest_tilt) for c in chunk])
                pos, quat = tilted_about_lowest(env.sim.root_pos, env.sim.root_quat, env.sim.site_pos, tilt)
            env.start_at_rest(np.arange(len(chunk)), pos, quat, **reference_velocities(bank, g, rest_velocity))
        if causal_delay is not None:
            env.set_causal(np.arange(len(chunk)), causal_delay)
        n_run = bank.lengths[chunk] - first
        T = int(n_run.max())
        rec = np.zeros((len(chunk), T, 24, 3))
        qrec = np.zeros((len(chunk), T, env.sim.qpos.shape[1]))
        fell = np.zeros((len(chunk), T), bool)
        rec[:, 0] = env.sim.body_pos
        qrec[:, 0] = env.sim.qpos
        for t in range(1, T):
            obs = env.observe()
            act = policy(obs)
            env.sim.step(env.targets(act))
            env.frame = np.minimum(env.frame + 1, bank.lengths[env.clip] - 1)
            rec[:, t] = env.sim.body_pos
            qrec[:, t] = env.sim.qpos
            fell[:, t] = env.sim.fallen()
            bar.update(int((t < n_run).sum()))
        for i, c in enumerate(chunk):
            out[int(c)] = (rec[i, :n_run[i]], qrec[i, :n_run[i]], fell[i, :n_run[i]])
    bar.close()
    return out


def evaluate(bank: ReferenceBank, policy, env_cfg: EnvConfig, clip_ids=None, fps: float = 30.0,
             progress: bool = True, rest_at: float | None = None, rest_velocity: float = 0.0,
             causal_delay: int | None = None, rest_tilt: float = 0.0) -> list[ClipResult]:
    if rest_at is not None:  # recovery needs time to show: clips with under a second left after rest_at are skipped
        ids = np.arange(bank.num_clips) if clip_ids is None else np.asarray(clip_ids)
        clip_ids = ids[bank.lengths[ids] - np.array([rest_frame(bank, c, rest_at, fps) for c in ids]) >= fps]
        if not len(clip_ids):
            raise ValueError(f"evaluate: no clip runs a second past rest_at = {rest_at} s")
    sims = rollout_clips(bank, policy, env_cfg, clip_ids, progress=progress, rest_at=rest_at,
                         rest_velocity=rest_velocity, causal_delay=causal_delay, rest_tilt=rest_tilt)
    results = []
    for c, (pred, _, fell) in sims.items():
        s = bank.starts[c] + rest_frame(bank, c, rest_at)
        gt = bank.body_pos[s:bank.starts[c] + bank.lengths[c]]
        err = metrics.per_frame_global_error(pred, gt)
        results.append(ClipResult(
            name=bank.names[c], content=bank.contents[c], frames=len(gt),
            success=bool(err.max() <= 500.0), mpjpe_g=float(err.mean()), mpjpe=metrics.mpjpe(pred, gt),
            acc=metrics.accel_error(pred, gt, fps), vel=metrics.vel_error(pred, gt), max_err_mm=float(err.max()),
            survived_s=float((np.argmax(err > 500.0) if (err > 500.0).any() else len(err)) / fps),
            fell=bool(fell.any())))
    return results


def summarize(results: list[ClipResult]) -> dict:
    def agg(rs):
        ok = [r for r in rs if r.success]
        return {"clips": len(rs), "SR": float(np.mean([r.success for r in rs])) if rs else float("nan"),
                "MPJPE-G": float(np.mean([r.mpjpe_g for r in ok])) if ok else float("nan"),
                "MPJPE": float(np.mean([r.mpjpe for r in ok])) if ok else float("nan"),
                "ACC": float(np.mean([r.acc for r in ok])) if ok else float("nan"),
                "VEL": float(np.mean([r.vel for r in ok])) if ok else float("nan"),
                "survived_s": float(np.mean([r.survived_s for r in rs])) if rs else float("nan"),
                "fell": float(np.mean([r.fell for r in rs])) if rs else float("nan"),
                "clip_s": float(np.mean([r.frames / 30.0 for r in rs])) if rs else float("nan")}
    by = defaultdict(list)
    for r in results:
        by[r.content or "?"].append(r)
    return {"all": agg(results), "by_content": {k: agg(v) for k, v in sorted(by.items())}}


def write_report(results: list[ClipResult], out_dir: str | Path, title: str) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summ = summarize(results)
    with open(out / "clips.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(vars(results[0]).keys()))
        w.writeheader()
        for r in results:
            w.writerow(vars(r))
    (out / "summary.json").write_text(json.dumps(summ, indent=2))
    lines = [f"### {title}", "", "| content | clips | SR | MPJPE-G (mm) | MPJPE (mm) | ACC (m/s²) | VEL (mm/frame) | survived (s) of clip (s) | fell |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    rows = list(summ["by_content"].items()) + [("**all**", summ["all"])]
    for k, v in rows:
        lines.append(f"| {k} | {v['clips']} | {100 * v['SR']:.1f} % | {v['MPJPE-G']:.1f} | {v['MPJPE']:.1f} | "
                     f"{v['ACC']:.2f} | {v['VEL']:.2f} | {v['survived_s']:.2f} of {v['clip_s']:.1f} | "
                     f"{100 * v['fell']:.1f} % |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    return summ


def render_side_by_side(sim_qpos: np.ndarray, ref_qpos: np.ndarray, out: str | Path, fps: float = 30.0,
                        width: int = 480, height: int = 480) -> Path:
    """Simulated humanoid (left) beside its reference (right), one tracking camera, mp4."""
    import cv2
    import mujoco

    from physhmr.sim.humanoid import build_model
    model = build_model()
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height, width)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = 3.5, 135.0, -15.0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (2 * width, height))
    if not w.isOpened():
        raise RuntimeError(f"{out}: OpenCV cannot open an 'mp4v' writer")
    try:
        for t in range(min(len(sim_qpos), len(ref_qpos))):
            frames = []
            for q, label in ((sim_qpos[t], "simulated"), (ref_qpos[t], "reference")):
                data.qpos[:] = q
                mujoco.mj_kinematics(model, data)
                cam.lookat[:] = [ref_qpos[t, 0], ref_qpos[t, 1], 0.9]
                renderer.update_scene(data, camera=cam)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                img = np.ascontiguousarray(renderer.render()[:, :, ::-1])
                cv2.putText(img, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (20, 20, 20), 2)
                frames.append(img)
            w.write(np.hstack(frames))
    finally:
        w.release()
        renderer.close()
    return out
