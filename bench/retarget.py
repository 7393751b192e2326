"""Retargeting report over the shared Bandai-Namco clips -> a markdown section of docs/motion.md.

    python bench/retarget.py                       # all clips under $PHYSHMR_SHARED/mocap/bandai-namco
    python bench/retarget.py --every 10            # every 10th clip (quick look)
    python bench/retarget.py --out-lib /work/data/bandai_lib.npz   # also save the library it built

For every clip: the joint position error of the retargeted humanoid against the uniformly scaled
source joints (after the rotation transfer and after the position refinement), the largest
per-frame hinge jump, limit violations, and foot contact figures of the reference motion itself
(DESIGN.md's FS through ``sim.metrics``: a foot joint is in contact when < 5 cm above the floor
and moving < 1 cm/frame; FS = its mean horizontal displacement on those frames) for both the
retargeted clip and the source mocap (its joints scaled and height-offset like the humanoid), and
penetration = how far the lowest sole point goes below z = 0.
The tables replace the text between the ``<!-- retarget-report -->`` markers in docs/motion.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.motion import MotionLibrary
from physhmr.sim.retarget import FOOT_JOINTS, RetargetResult, foot_metrics, import_many, load_map

REPO = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- retarget-report -->", "<!-- /retarget-report -->"
LEGS = ("L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe")
ARMS = ("L_Elbow", "L_Wrist", "R_Elbow", "R_Wrist")
FEET = ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")
TRUNK = ("Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "R_Thorax")


@dataclass
class ClipRow:
    name: str
    group: str
    frames: int
    err_mean: float        # m, after refinement
    err_max: float
    err0_mean: float       # m, rotation transfer only
    per_body: np.ndarray   # (K,) mean error per position-mapped body
    err_legs: float        # m, hips, knees, ankles, toes
    err_feet: float        # m, ankles, toes (fitted firmest)
    trunk_dev: float       # deg, per frame the largest |refined - transferred| trunk hinge, mean over frames
    pitch: np.ndarray      # deg, foot pitch (toe down > 0) on the clip's stance frames
    err_arms: float        # m, elbows, wrists (fitted lightly)
    jump: float            # rad, largest per-frame hinge change
    limit_frac: float      # fraction of frames with any hinge > 1 deg outside its limits
    fs_ref: float          # mm/frame, retargeted clip
    pen_ref: float         # mm, deepest sole below the floor
    fs_src: float          # mm/frame, source mocap (scaled)
    contact_src: float


def source_foot_sliding(res: RetargetResult) -> tuple[float, float]:
    """DESIGN.md FS of the source mocap's own foot joints (scaled, height offset applied, mapped to
    our L/R ankle and toe): (mm/frame, contact fraction).  Bandai's ankle joint stands ~11 cm above
    the floor, so its ankles rarely count as in contact; its toes (~4 cm) do."""
    from physhmr.sim.metrics import contact_mask, foot_sliding

    idx = [res.error_bodies.index(b) for b in FOOT_JOINTS if b in res.error_bodies]
    feet = res.target_positions[:, idx]
    contact = contact_mask(feet)
    fs = foot_sliding(feet, contact) if feet.shape[0] > 1 else 0.0
    return float(fs), float(contact.mean())


def stance_foot_pitch(clip) -> np.ndarray:
    """Pitch (deg, toe down > 0) of each foot body on its stance frames: toe joint in contact by
    DESIGN.md's rule and ankle joint < 12 cm high and slow.  Our zero ankle pose is a flat foot."""
    from physhmr.sim import rotations as rot
    from physhmr.sim.metrics import contact_mask

    out = []
    for side in "LR":
        ai, ti = sk.BODY_INDEX[f"{side}_Ankle"], sk.BODY_INDEX[f"{side}_Toe"]
        feet = clip.body_pos[:, [ai, ti]]
        stance = contact_mask(feet)[:, 1] & contact_mask(feet, height=0.12)[:, 0]
        R = rot.quat_to_mat(clip.body_quat[stance, ai])
        out.append(np.degrees(np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))))
    return np.concatenate(out)


def clip_row(res: RetargetResult) -> ClipRow:
    c = res.clip
    meta = c.meta
    group = f"{meta.get('dataset', '?')} {meta.get('content', '?')}"
    fm = foot_metrics(c)
    fs_src, contact_src = source_foot_sliding(res)
    lo, hi = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]
    out = np.maximum(c.hinges - hi, lo - c.hinges).max(axis=1) > np.deg2rad(1.0)
    jump = float(np.abs(np.diff(c.hinges, axis=0)).max()) if c.num_frames > 1 else 0.0
    legs = [res.error_bodies.index(b) for b in LEGS if b in res.error_bodies]
    arms = [res.error_bodies.index(b) for b in ARMS if b in res.error_bodies]
    feet = [res.error_bodies.index(b) for b in FEET if b in res.error_bodies]
    trunk_dev = float("nan")
    if res.transfer_hinges is not None and res.transfer_hinges.shape == c.hinges.shape:
        ti = np.concatenate([3 * sk.JOINT_BODIES.index(b) + np.arange(3) for b in TRUNK])
        trunk_dev = float(np.degrees(np.abs(c.hinges[:, ti] - res.transfer_hinges[:, ti]).max(axis=1).mean()))
    return ClipRow(c.name, group, c.num_frames, float(res.error_refined.mean()), float(res.error_refined.max()),
                   float(res.error_transfer.mean()), res.error_refined.mean(axis=0),
                   float(res.error_refined[:, legs].mean()), float(res.error_refined[:, feet].mean()), trunk_dev,
                   stance_foot_pitch(c),
                   float(res.error_refined[:, arms].mean()), jump, float(out.mean()),
                   fm.sliding_mm_per_frame, fm.max_penetration_mm, fs_src, contact_src)


def _wavg(rows, key):
    w = np.array([r.frames for r in rows], dtype=float)
    return float(np.sum(w * np.array([getattr(r, key) for r in rows])) / w.sum())


def markdown(rows: list[ClipRow], bodies: tuple[str, ...], seconds: float, n_files: int, failures) -> str:
    lines = []
    frames = sum(r.frames for r in rows)
    lines.append(f"{len(rows)} of {n_files} clips ({frames} frames at 30 fps) retargeted in {seconds:.0f} s on this "
                 f"2-core machine ({seconds / max(len(rows), 1):.2f} s a clip); {len(failures)} file(s) failed.")
    lines.append("")
    lines.append("Errors: distance from each humanoid joint to its source joint (the source scaled uniformly), "
                 "frame-weighted means over clips; legs = hips, knees, ankles, toes; feet = ankles, toes; "
                 "arms = elbows, wrists; all = the 19 mapped joints (all fitted); \"max\" over all frames and "
                 "joints. Trunk dev = per frame the largest change of a spine/neck/head/clavicle hinge from the "
                 "rotation transfer, mean over frames (deg). FS in mm/frame, penetration in mm.")
    lines.append("")
    lines.append("| group | clips | frames | legs err (cm) | feet err (cm) | arms err (cm) | all 19 joints err (cm) "
                 "| max (cm) | all, rotation transfer only (cm) | trunk dev (deg) | max hinge jump (rad) "
                 "| frames outside limits | FS reference | FS source | max penetration |")
    lines.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    groups = defaultdict(list)
    for r in rows:
        groups[r.group].append(r)

    def row(label, rs):
        return (f"| {label} | {len(rs)} | {sum(r.frames for r in rs)} | {_wavg(rs, 'err_legs') * 100:.2f} | "
                f"{_wavg(rs, 'err_feet') * 100:.2f} | {_wavg(rs, 'err_arms') * 100:.2f} | {_wavg(rs, 'err_mean') * 100:.2f} | "
                f"{max(r.err_max for r in rs) * 100:.1f} | {_wavg(rs, 'err0_mean') * 100:.2f} | {_wavg(rs, 'trunk_dev'):.1f} | "
                f"{max(r.jump for r in rs):.2f} | {_wavg(rs, 'limit_frac') * 100:.1f} % | {_wavg(rs, 'fs_ref'):.2f} | "
                f"{_wavg(rs, 'fs_src'):.2f} | {max(r.pen_ref for r in rs):.1f} |")

    for g in sorted(groups):
        lines.append(row(g, groups[g]))
    lines.append(row("**all**", rows))
    lines.append("")
    lines.append("Mean error per joint (cm, all clips):")
    lines.append("")
    per = np.sum([r.per_body * r.frames for r in rows], axis=0) / frames
    lines.append("| " + " | ".join(bodies) + " |")
    lines.append("|" + "---:|" * len(bodies))
    lines.append("| " + " | ".join(f"{v * 100:.1f}" for v in per) + " |")
    worst = sorted(rows, key=lambda r: -r.err_mean)[:5]
    lines.append("")
    lines.append("Worst clips by mean error: " + ", ".join(f"{r.name} ({r.err_mean * 100:.1f} cm)" for r in worst) + ".")
    pitch = np.concatenate([r.pitch for r in rows])
    if pitch.size:
        lines.append(f"Stance feet (toe joint in contact, ankle joint < 12 cm and slow; {pitch.size} foot-frames): "
                     f"pitch median {np.median(pitch):.1f} deg toe-down, 10-90 % {np.percentile(pitch, 10):.1f} to "
                     f"{np.percentile(pitch, 90):.1f} deg (0 = flat; the rotation transfer's median is ~0).")
    wr = [r for r in rows if r.group.split(" ", 1)[-1].startswith(("wave", "raise"))]
    if wr:
        w = max(wr, key=lambda r: r.jump)
        lines.append(f"Largest per-frame hinge jump on the {len(wr)} wave and raise clips: {w.jump:.2f} rad ({w.name}).")
    jumps = sorted(rows, key=lambda r: -r.jump)[:5]
    lines.append("Largest hinge jumps: " + ", ".join(f"{r.name} ({r.jump:.2f} rad)" for r in jumps) + ".")
    for path, msg in failures:
        lines.append(f"- failed: `{Path(path).name}`: {msg}")
    return "\n".join(lines)


def write_section(doc: Path, text: str) -> None:
    body = doc.read_text() if doc.exists() else f"# Motions\n\n{BEGIN}\n{END}\n"
    if BEGIN not in body or END not in body:
        body = body.rstrip() + f"\n\n## Retargeting report\n\n{BEGIN}\n{END}\n"
    a, b = body.index(BEGIN) + len(BEGIN), body.index(END)
    doc.write_text(body[:a] + "\n" + text + "\n" + body[b:])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    shared = Path(os.environ.get("PHYSHMR_SHARED", REPO / ".." / "shared"))
    ap.add_argument("--data", default=str(shared / "mocap" / "bandai-namco"), help="folder with the BVH files")
    ap.add_argument("--map", default=None, help="joint map TOML (default: the Bandai map)")
    ap.add_argument("--every", type=int, default=1, help="use every n-th file (sorted)")
    ap.add_argument("--out-lib", default=None, help="also save the retargeted clips as a MotionLibrary npz")
    ap.add_argument("--doc", default=str(REPO / "docs" / "motion.md"), help="markdown file to update")
    args = ap.parse_args(argv)
    data = Path(args.data)
    paths = sorted(data.rglob("*.bvh"))[::args.every]
    if not paths:
        print(f"no BVH files under {data} (set PHYSHMR_SHARED or --data)", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    rep = import_many(paths, load_map(args.map))
    seconds = time.perf_counter() - t0
    if not rep.results:
        print("nothing imported", file=sys.stderr)
        return 1
    rows = [clip_row(r) for r in rep.results]
    text = markdown(rows, rep.results[0].error_bodies, seconds, len(paths), rep.failures)
    write_section(Path(args.doc), text)
    print(text)
    if args.out_lib:
        MotionLibrary(r.clip for r in rep.results).save(args.out_lib)
        print(f"wrote {args.out_lib}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
