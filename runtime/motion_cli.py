"""``physhmr motion ...``: import BVH into a motion library, inspect it, render or export clips.

- ``physhmr motion import <bvh or folder>... --map TOML --out lib.npz`` (Bandai map by default;
  ``--split test_split.txt --exclude-split`` / ``--only-split``); a folder import reports bad files
  and keeps the good ones.
- ``physhmr motion info lib.npz``: clips, frames, content counts.
- ``physhmr motion render lib.npz --clip NAME --out clip.mp4``: kinematic playback, offscreen
  MuJoCo (MUJOCO_GL=egl or osmesa), shadows and reflections off, written with OpenCV 'mp4v'.
- ``physhmr motion export-bvh lib.npz --clip NAME --out clip.bvh``: our skeleton as BVH.
- ``physhmr motion graft lib.npz --split-file test_split.txt --count 30 --with-bases --out g.npz``: train walks
  with a train gesture's arms (``sim.motion.graft_arms``; what ``run.graft_arms`` adds to training), for the
  benchmark (``bench quality --library g.npz --split-file g.split.txt``).

Heavy imports (mujoco, OpenCV) happen inside the commands, so ``physhmr --help`` stays fast and
``MUJOCO_GL`` can still be chosen before mujoco loads.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from pathlib import Path

from .cli import CLIError


def _cli_error(msg: str) -> CLIError:
    return CLIError(msg)


def collect_bvh(inputs: list[str]) -> list[Path]:
    """Files given directly, plus every ``*.bvh`` below the given folders (sorted)."""
    out: list[Path] = []
    for s in inputs:
        p = Path(s)
        if p.is_dir():
            out += sorted(p.rglob("*.bvh"))
        elif p.is_file():
            out.append(p)
        else:
            raise _cli_error(f"{p}: no such file or folder")
    seen, uniq = set(), []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            uniq.append(p)
    return uniq


def _import(args: argparse.Namespace) -> int:
    from physhmr.sim.motion import MotionLibrary, in_split, read_split_file
    from physhmr.sim.retarget import RefineOptions, RetargetError, import_many, load_map

    paths = collect_bvh(args.inputs)
    if args.split:
        entries = read_split_file(args.split)
        if args.only_split:
            paths = [p for p in paths if in_split(p.stem, str(p), entries)]
        elif args.exclude_split:
            paths = [p for p in paths if not in_split(p.stem, str(p), entries)]
    elif args.only_split or args.exclude_split:
        raise _cli_error("--only-split / --exclude-split need --split FILE")
    if not paths:
        raise _cli_error("no BVH files to import")
    try:
        if args.map == "identity":  # our own skeleton, written in the given convention
            from physhmr.sim.retarget import JointMap
            jmap = JointMap.identity(up=args.up or "y", units=args.units or "cm")
        else:
            jmap = load_map(args.map)
    except RetargetError as exc:
        raise _cli_error(str(exc)) from None
    if args.units or args.up:
        import dataclasses
        jmap = dataclasses.replace(jmap, units=args.units or jmap.units, up=args.up or jmap.up)
    refine = None if args.no_refine else RefineOptions(iterations=args.iterations)
    rep = import_many(paths, jmap, refine=refine, fps=args.fps, progress=not args.quiet)
    for path, msg in rep.failures:
        print(f"skipped {path}: {msg}", file=sys.stderr)
    if not rep.results:
        raise _cli_error(f"none of the {len(paths)} files imported")
    lib = MotionLibrary(r.clip for r in rep.results)
    lib.save(args.out)
    import numpy as np
    err = np.concatenate([r.error_refined.ravel() for r in rep.results])
    print(f"wrote {args.out}: {len(lib)} clips, {lib.total_frames} frames ({lib.total_seconds / 60:.1f} min) "
          f"in {rep.seconds:.0f} s; {len(rep.failures)} file(s) skipped; "
          f"joint error mean {err.mean() * 100:.2f} cm, max {err.max() * 100:.1f} cm")
    return 0 if not rep.failures else 1 if args.strict else 0


def _load_clip(path: str, name: str | None):
    import numpy as np

    from physhmr.sim.motion import MotionClip, MotionError, MotionLibrary
    try:
        z = np.load(path, allow_pickle=False)
        fmt = json.loads(str(z["header"])).get("format") if "header" in z else None
    except (OSError, ValueError) as exc:
        raise _cli_error(f"{path}: cannot read: {exc}") from None
    try:
        if fmt == "physhmr.motion_clip":
            return MotionClip.load(path)
        lib = MotionLibrary.load(path)
    except MotionError as exc:
        raise _cli_error(str(exc)) from None
    if name is None:
        raise _cli_error(f"{path} holds {len(lib)} clips; choose one with --clip (e.g. {lib.names[0]})")
    try:
        return lib[name]
    except KeyError:
        close = [n for n in lib.names if name.lower() in n.lower()][:5]
        hint = f"; similar: {', '.join(close)}" if close else ""
        raise _cli_error(f"{path}: no clip named {name!r}{hint}") from None


def _info(args: argparse.Namespace) -> int:
    from physhmr.sim.motion import MotionError, MotionLibrary
    try:
        lib = MotionLibrary.load(args.library)
    except MotionError as exc:
        raise _cli_error(str(exc)) from None
    print(f"{args.library}: {len(lib)} clips, {lib.total_frames} frames, {lib.total_seconds / 60:.1f} min")
    contents = Counter(c.meta.get("content", "?") for c in lib)
    print("content: " + ", ".join(f"{k} {v}" for k, v in sorted(contents.items())))
    if args.list:
        for c in lib:
            print(f"  {c.name}  {c.num_frames} frames @ {c.fps:g} fps")
    return 0


def render_clip(clip, out: str | Path, *, width: int = 640, height: int = 480, fps: float | None = None,
                distance: float = 3.5, azimuth: float = 135.0, elevation: float = -15.0, sheet: int = 0) -> Path:
    """Render kinematic playback of a clip to an mp4 (offscreen MuJoCo, camera following the pelvis).

    ``sheet > 0``: instead, a PNG contact sheet of that many evenly spaced frames side by side.
    MUJOCO_GL must name a working offscreen backend (egl, osmesa) before mujoco is first imported.
    """
    import cv2
    import mujoco
    import numpy as np

    from physhmr.sim.humanoid import HINGE_QPOS, ROOT_POS, ROOT_QUAT, build_model

    model = build_model()
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as exc:  # mujoco raises several types when no GL context can be made
        raise _cli_error(f"offscreen rendering unavailable with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {exc}; "
                         f"try MUJOCO_GL=egl or MUJOCO_GL=osmesa") from None
    model.vis.headlight.ambient[:] = 0.45
    model.vis.headlight.diffuse[:] = 0.6
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE   # follows the pelvis (set per frame), fixed angles
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    opt = mujoco.MjvOption()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames = (np.linspace(0, clip.num_frames - 1, sheet).round().astype(int) if sheet > 0
              else np.arange(clip.num_frames))
    writer = None
    if sheet <= 0:
        writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), float(fps or clip.fps), (width, height))
        if not writer.isOpened():
            raise _cli_error(f"{out}: OpenCV cannot open an 'mp4v' writer")
    tiles = []
    try:
        for t in frames:
            data.qpos[ROOT_POS] = clip.root_pos[t]
            data.qpos[ROOT_QUAT] = clip.root_quat[t]
            data.qpos[HINGE_QPOS] = clip.hinges[t]
            mujoco.mj_kinematics(model, data)
            cam.lookat[:] = [clip.root_pos[t, 0], clip.root_pos[t, 1], 0.9]
            renderer.update_scene(data, camera=cam, scene_option=opt)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            bgr = np.ascontiguousarray(renderer.render()[:, :, ::-1])
            if writer is not None:
                writer.write(bgr)
            else:
                tiles.append(bgr)
    finally:
        if writer is not None:
            writer.release()
        renderer.close()
    if tiles and not cv2.imwrite(str(out), np.concatenate(tiles, axis=1)):
        raise _cli_error(f"{out}: OpenCV cannot write the image")
    return out


def _render(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco
    clip = _load_clip(args.library, args.clip)
    sheet = args.sheet if args.sheet else (5 if str(args.out).lower().endswith(".png") else 0)
    out = render_clip(clip, args.out, width=args.width, height=args.height, sheet=sheet)
    what = f"{sheet} frames" if sheet else f"{clip.num_frames} frames at {clip.fps:g} fps"
    print(f"wrote {out}: {what} of {clip.name}")
    return 0


def _export_bvh(args: argparse.Namespace) -> int:
    from physhmr.sim.bvh import write_bvh
    from physhmr.sim.retarget import clip_to_bvh
    clip = _load_clip(args.library, args.clip)
    out = write_bvh(args.out, clip_to_bvh(clip, up=args.up, units=args.units))
    print(f"wrote {out}: {clip.num_frames} frames of {clip.name}")
    return 0


def _graft(args: argparse.Namespace) -> int:
    from physhmr.sim.motion import MotionError, MotionLibrary, grafted_clips

    lib = MotionLibrary.load(args.library)
    train = [lib[n] for n in (lib.split_names(args.split_file)[0] if args.split_file else lib.names)]
    try:
        grafts = grafted_clips(train, args.count, args.bases.split(","), args.donors.split(","), args.seed,
                               sides=args.sides, mirror=args.mirror)
    except MotionError as exc:
        raise _cli_error(str(exc)) from None
    clips = list(grafts)
    if args.with_bases:
        names = {c.meta["graft_base"] for c in grafts}
        clips += [lib[n] for n in sorted(names)]
    out = MotionLibrary(clips).save(args.out)
    split = Path(args.out).with_suffix(".split.txt")
    split.write_text("".join(f"{c.name}\n" for c in clips))
    print(f"wrote {out}: {len(grafts)} grafted clips" + (f" + {len(clips) - len(grafts)} bases" if args.with_bases else "")
          + f"; {split} lists them all (bench quality --library {out} --split-file {split})")
    return 0


def _mirror(args: argparse.Namespace) -> int:
    from physhmr.sim.motion import MotionLibrary, mirror_clip

    lib = MotionLibrary.load(args.library)
    names = lib.names if not args.contents else [n for n in lib.names if str(lib[n].meta.get("content", "")).startswith(
        tuple(args.contents.split(",")))]
    if not names:
        raise _cli_error(f"{args.library}: no clip's content starts with {args.contents!r}")
    clips = [mirror_clip(lib[n], name=n if args.keep_names else None) for n in names]
    out = MotionLibrary(clips).save(args.out)
    print(f"wrote {out}: the mirror images of {len(clips)} clips"
          + (" under their own names (a split file of the library selects their mirrors)" if args.keep_names else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("motion", help="motion clips: BVH import, library, rendering")
    s = p.add_subparsers(dest="motion_command", metavar="MOTION_COMMAND", required=True)

    i = s.add_parser("import", help="retarget BVH files (or folders of them) into a motion library .npz")
    i.add_argument("inputs", nargs="+", help="BVH files and/or folders (searched recursively)")
    i.add_argument("--map", default=None, help="joint map TOML (default: the shipped Bandai-Namco map; 'identity' for BVH of our own skeleton)")
    i.add_argument("--out", required=True, help="output library .npz")
    i.add_argument("--units", choices=("cm", "m", "mm", "inch", "ft"), default=None,
                   help="units of the BVH files (default: the map's [source] units)")
    i.add_argument("--up", choices=("y", "z"), default=None,
                   help="up axis of the BVH files (default: the map's; the map's twist axes are in the file's axes)")
    i.add_argument("--fps", type=float, default=30.0, help="resample every clip to this rate (default 30)")
    i.add_argument("--split", default=None, help="split file (one BVH path per line), e.g. test_split.txt")
    g = i.add_mutually_exclusive_group()
    g.add_argument("--exclude-split", action="store_true", help="import only files NOT in --split")
    g.add_argument("--only-split", action="store_true", help="import only files in --split")
    i.add_argument("--iterations", type=int, default=10, help="position-refinement iterations (default 10)")
    i.add_argument("--no-refine", action="store_true", help="skip the position refinement (rotation transfer only)")
    i.add_argument("--strict", action="store_true", help="exit 1 when any file was skipped")
    i.add_argument("--quiet", action="store_true", help="no progress bar")
    i.set_defaults(func=_import)

    n = s.add_parser("info", help="summarise a motion library")
    n.add_argument("library")
    n.add_argument("--list", action="store_true", help="list every clip")
    n.set_defaults(func=_info)

    r = s.add_parser("render", help="render a clip's kinematic playback to mp4 (offscreen MuJoCo)")
    r.add_argument("library", help="library .npz or single-clip .npz")
    r.add_argument("--clip", default=None, help="clip name (needed for a library)")
    r.add_argument("--out", required=True, help="output .mp4 (or .png: a contact sheet of --sheet frames)")
    r.add_argument("--sheet", type=int, default=0, help="frames in a PNG contact sheet (default 5 for .png)")
    r.add_argument("--width", type=int, default=640)
    r.add_argument("--height", type=int, default=480)
    r.set_defaults(func=_render)

    g = s.add_parser("graft", help="a library of clips with another clip's arms (walks with a gesture's arms), "
                     "drawn from a library's train split as run.graft_arms draws them")
    g.add_argument("library")
    g.add_argument("--out", required=True, help="output library .npz (a split file naming its clips is written beside it)")
    g.add_argument("--count", type=int, default=30)
    g.add_argument("--seed", type=int, default=0, help="the run.seed whose draws to repeat (default 0)")
    g.add_argument("--split-file", default=None, help="draw only from clips NOT in this split (e.g. test_split.txt)")
    g.add_argument("--bases", default="walk", help="comma list of base content prefixes (default walk)")
    g.add_argument("--donors", default="wave,raise-up,bye,guide,call,respond",
                   help="comma list of donor content prefixes")
    g.add_argument("--sides", action="store_true", help="each arm from its own donor and frame (run.graft_sides)")
    g.add_argument("--mirror", type=float, default=0.0,
                   help="chance an arm comes mirrored from the donor's other side (run.graft_mirror; default 0)")
    g.add_argument("--with-bases", action="store_true", help="also write the base clips unchanged (a paired control)")
    g.set_defaults(func=_graft)

    m = s.add_parser("mirror", help="a library of clips' mirror images (left and right swapped; what run.mirror adds)")
    m.add_argument("library")
    m.add_argument("--out", required=True, help="output library .npz")
    m.add_argument("--contents", default="", help="comma list of content prefixes to mirror (default: every clip)")
    m.add_argument("--keep-names", action="store_true",
                   help="name each mirror as its clip (so the library's split file, e.g. test_split.txt, selects them)")
    m.set_defaults(func=_mirror)

    e = s.add_parser("export-bvh", help="write a clip as BVH of our skeleton")
    e.add_argument("library", help="library .npz or single-clip .npz")
    e.add_argument("--clip", default=None)
    e.add_argument("--out", required=True)
    e.add_argument("--up", choices=("y", "z"), default="y", help="up axis of the written file (default y)")
    e.add_argument("--units", choices=("cm", "m"), default="cm")
    e.set_defaults(func=_export_bvh)
