"""Policy bundles: a folder of ONNX files plus ``manifest.json``, and the loader that validates it.

The manifest pins everything the runtime must agree with: the observation-spec version (and a
hash of its layouts), the physics-spec version, the skeleton version, the joint order, the
control dt, the action mapping (mode, scale, offset), and the sha256 of each ONNX file.  The
loader refuses a mismatched or altered bundle with a ``BundleError`` naming the field.

Manifest (format 1)::

    {"format": 1, "kind": "teacher" | "student" | "encoder+student",
     "obs_spec_version": 1, "obs_spec_hash": "...", "physics_spec_version": 1,
     "skeleton_version": 1, "joint_names": [69 hinge names], "dt": 0.0333,
     "action": {"mode": "residual" | "absolute", "scale": [69], "offset": [69]},
     "inputs": {"policy": ["teacher"]},            # obs groups each model reads
     "files": {"policy": {"path": "policy.onnx", "sha256": "..."}, ...},
     "training": {...}, "data": {"name": ..., "licence": ...}, "metrics": {...}}

torch is never imported here; ``onnxruntime`` sessions are created on demand.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physhmr.sim import obs_spec, skeleton
from physhmr.sim.physics_spec import PHYSICS_SPEC

FORMAT_VERSION = 1
KINDS = ("teacher", "student", "encoder")
ACTION_MODES = ("residual", "absolute")


class BundleError(ValueError):
    """A bundle that cannot be used; the message names the bundle, the field and the values."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def expected_header(kind: str, action_mode: str) -> dict:
    """The manifest fields a bundle of this build must carry (used by exporters and the loader)."""
    return {
        "format": FORMAT_VERSION,
        "kind": kind,
        "obs_spec_version": obs_spec.OBS_SPEC_VERSION,
        "obs_spec_hash": obs_spec.spec_hash(),
        "physics_spec_version": PHYSICS_SPEC.version,
        "skeleton_version": skeleton.SKELETON_VERSION,
        "joint_names": list(skeleton.HINGE_NAMES),
        "dt": PHYSICS_SPEC.control_dt,
        "action": {"mode": action_mode, "scale": skeleton.ACTION_SCALE.tolist(),
                   "offset": skeleton.ACTION_OFFSET.tolist()},
    }


def write_manifest(folder: str | Path, kind: str, action_mode: str, files: dict[str, str],
                   inputs: dict[str, list[str]], extra: dict | None = None) -> Path:
    """Write ``manifest.json`` for ONNX files already in ``folder`` (hashing them)."""
    folder = Path(folder)
    man = expected_header(kind, action_mode)
    man["inputs"] = inputs
    man["files"] = {}
    for key, rel in files.items():
        p = folder / rel
        if not p.is_file():
            raise BundleError(f"bundle {folder}: file for {key!r} missing: {p}")
        man["files"][key] = {"path": rel, "sha256": sha256_file(p)}
    if extra:
        for k, v in extra.items():
            if k in man:
                raise BundleError(f"bundle {folder}: extra field {k!r} would overwrite a contract field")
            man[k] = v
    path = folder / "manifest.json"
    path.write_text(json.dumps(man, indent=2) + "\n")
    return path


@dataclass
class Bundle:
    folder: Path
    manifest: dict
    _sessions: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def action_mode(self) -> str:
        return self.manifest["action"]["mode"]

    @property
    def action_scale(self) -> np.ndarray:
        return np.asarray(self.manifest["action"]["scale"], dtype=np.float64)

    @property
    def action_offset(self) -> np.ndarray:
        return np.asarray(self.manifest["action"]["offset"], dtype=np.float64)

    def path(self, key: str) -> Path:
        try:
            return self.folder / self.manifest["files"][key]["path"]
        except KeyError:
            raise BundleError(f"bundle {self.folder}: manifest has no file {key!r} "
                              f"(has {sorted(self.manifest.get('files', {}))})") from None

    def session(self, key: str, threads: int = 1):
        """An onnxruntime session for file ``key``: ``threads`` intra-op threads, no spinning."""
        if key not in self._sessions:
            import onnxruntime as ort
            so = ort.SessionOptions()
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
            so.add_session_config_entry("session.inter_op.allow_spinning", "0")
            so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            self._sessions[key] = ort.InferenceSession(str(self.path(key)), so, providers=["CPUExecutionProvider"])
        return self._sessions[key]


def _fail(folder: Path, fld: str, got, want) -> None:
    raise BundleError(f"bundle {folder}: manifest field {fld!r} is {got!r}, this build needs {want!r}")


def load_bundle(folder: str | Path, *, kind: str | None = None, verify_hashes: bool = True) -> Bundle:
    """Load and validate a bundle folder.  Raises ``BundleError`` naming the first bad field."""
    folder = Path(folder)
    mpath = folder / "manifest.json"
    if not folder.is_dir():
        raise BundleError(f"bundle {folder}: not a folder")
    if not mpath.is_file():
        raise BundleError(f"bundle {folder}: no manifest.json")
    try:
        man = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"bundle {folder}: manifest.json is not valid JSON ({exc})") from None
    if not isinstance(man, dict):
        raise BundleError(f"bundle {folder}: manifest.json must be an object")
    for fld in ("format", "kind", "obs_spec_version", "obs_spec_hash", "physics_spec_version",
                "skeleton_version", "joint_names", "dt", "action", "files"):
        if fld not in man:
            raise BundleError(f"bundle {folder}: manifest lacks field {fld!r}")
    if man["kind"] not in KINDS:
        _fail(folder, "kind", man["kind"], KINDS)
    if kind is not None and man["kind"] != kind:
        _fail(folder, "kind", man["kind"], kind)
    act = man["action"]
    mode = act.get("mode") if isinstance(act, dict) else None
    if mode not in ACTION_MODES:
        _fail(folder, "action.mode", mode, ACTION_MODES)
    want = expected_header(man["kind"], mode)
    for fld in ("format", "obs_spec_version", "obs_spec_hash", "skeleton_version"):
        if man[fld] != want[fld]:
            _fail(folder, fld, man[fld], want[fld])
    physics_ok = (PHYSICS_SPEC.version, *PHYSICS_SPEC.loads_versions)
    if man["physics_spec_version"] not in physics_ok:
        _fail(folder, "physics_spec_version", man["physics_spec_version"],
              physics_ok[0] if len(physics_ok) == 1 else " or ".join(map(str, physics_ok)))
    if list(man["joint_names"]) != want["joint_names"]:
        bad = next((i for i, (a, b) in enumerate(zip(man["joint_names"], want["joint_names"])) if a != b),
                   min(len(man["joint_names"]), len(want["joint_names"])))
        raise BundleError(f"bundle {folder}: manifest field 'joint_names' differs at index {bad} "
                          f"({man['joint_names'][bad] if bad < len(man['joint_names']) else '<missing>'!r} vs "
                          f"{want['joint_names'][bad] if bad < len(want['joint_names']) else '<missing>'!r})")
    if abs(float(man["dt"]) - want["dt"]) > 1e-9:
        _fail(folder, "dt", man["dt"], want["dt"])
    for sub in ("scale", "offset"):
        v = np.asarray(act.get(sub, []), dtype=np.float64)
        if v.shape != (skeleton.NUM_HINGES,) or not np.allclose(v, want["action"][sub], atol=1e-9):
            raise BundleError(f"bundle {folder}: manifest field 'action.{sub}' does not match the skeleton's action mapping")
    if not isinstance(man["files"], dict) or not man["files"]:
        raise BundleError(f"bundle {folder}: manifest field 'files' is empty")
    for key, ent in man["files"].items():
        p = folder / ent.get("path", "")
        if not p.is_file():
            raise BundleError(f"bundle {folder}: manifest field 'files.{key}.path' points to a missing file {p}")
        if verify_hashes:
            digest = sha256_file(p)
            if digest != ent.get("sha256"):
                raise BundleError(f"bundle {folder}: manifest field 'files.{key}.sha256' does not match {p.name} "
                                  f"(file was altered: {digest[:12]}… vs {str(ent.get('sha256'))[:12]}…)")
    return Bundle(folder=folder, manifest=man)
