"""A live pose stream over UDP: OSC messages in the VMC protocol (what VSeeFace, VMagicMirror,
Warudo and other VTuber tools read as a "VMC receiver").

Schema (one OSC bundle per control tick, sent to ``host:port``, default 127.0.0.1:39539):

* ``/VMC/Ext/OK  i:1``                                  — model loaded
* ``/VMC/Ext/T   f:time``                               — simulated time, seconds
* ``/VMC/Ext/Root/Pos s:"root" f:px py pz f:qx qy qz qw`` — the avatar root: origin, identity
* ``/VMC/Ext/Bone/Pos s:BONE f:px py pz f:qx qy qz qw``   — one per bone, Unity HumanBodyBones names:
  ``Hips`` carries the pelvis position and rotation in the world; every other bone its *local*
  position (the skeleton offset) and rotation relative to its parent.

Axes: Unity's (left-handed, Y-up, avatar facing +z) from ours (right-handed, Z-up, avatar facing
+x): ``p_unity = M p``, ``R_unity = M R Mᵀ`` with ``M = [[0,-1,0],[0,0,1],[1,0,0]]``.  Our zero pose
is a T-pose (arms along ±y), which is what VMC's identity rotations mean.  Quaternions are sent
x, y, z, w (Unity's order).  Positions in metres.  The ``L_Hand``/``R_Hand`` bodies (finger
bases) have no HumanBodyBones counterpart and are not sent.

OSC 1.0 encoding: address and type-tag strings NUL-terminated and padded to 4 bytes, int32 and
float32 big-endian; a bundle is ``"#bundle\\0"``, an 8-byte time tag (1 = immediately) and
size-prefixed elements.
"""

from __future__ import annotations

import socket
import struct

import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.rotations import mat_to_quat, quat_conj, quat_mul, quat_to_mat

DEFAULT_PORT = 39539

BONE_MAP: dict[str, str] = {
    "Pelvis": "Hips",
    "L_Hip": "LeftUpperLeg", "L_Knee": "LeftLowerLeg", "L_Ankle": "LeftFoot", "L_Toe": "LeftToes",
    "R_Hip": "RightUpperLeg", "R_Knee": "RightLowerLeg", "R_Ankle": "RightFoot", "R_Toe": "RightToes",
    "Torso": "Spine", "Spine": "Chest", "Chest": "UpperChest", "Neck": "Neck", "Head": "Head",
    "L_Thorax": "LeftShoulder", "L_Shoulder": "LeftUpperArm", "L_Elbow": "LeftLowerArm", "L_Wrist": "LeftHand",
    "R_Thorax": "RightShoulder", "R_Shoulder": "RightUpperArm", "R_Elbow": "RightLowerArm", "R_Wrist": "RightHand",
}
M = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def _pad(b: bytes) -> bytes:
    return b + b"\0" * (4 - len(b) % 4)


def osc_message(address: str, *args) -> bytes:
    tags, payload = ",", b""
    for a in args:
        if isinstance(a, str):
            tags += "s"
            payload += _pad(a.encode())
        elif isinstance(a, (bool, int, np.integer)):
            tags += "i"
            payload += struct.pack(">i", int(a))
        else:
            tags += "f"
            payload += struct.pack(">f", float(a))
    return _pad(address.encode()) + _pad(tags.encode()) + payload


def osc_bundle(messages: list[bytes]) -> bytes:
    out = _pad(b"#bundle") + struct.pack(">Q", 1)
    for m in messages:
        out += struct.pack(">i", len(m)) + m
    return out


def to_unity(pos: np.ndarray, quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and rotation (w, x, y, z) in our axes -> Unity position and (x, y, z, w)."""
    p = M @ np.asarray(pos, np.float64)
    R = M @ quat_to_mat(np.asarray(quat_wxyz, np.float64)) @ M.T
    q = mat_to_quat(R)
    return p, np.array([q[1], q[2], q[3], q[0]])


def vmc_messages(body_pos: np.ndarray, body_quat: np.ndarray, time_s: float) -> list[bytes]:
    """The VMC messages of one avatar state (world body positions (24, 3), rotations (24, 4) wxyz)."""
    msgs = [osc_message("/VMC/Ext/OK", 1), osc_message("/VMC/Ext/T", float(time_s)),
            osc_message("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)]
    for i, name in enumerate(sk.BODY_NAMES):
        bone = BONE_MAP.get(name)
        if bone is None:
            continue
        if i == 0:
            p, q = to_unity(body_pos[0], body_quat[0])
        else:
            parent = sk.PARENT_INDEX[i]
            local = quat_mul(quat_conj(body_quat[parent]), body_quat[i])
            p, q = to_unity(sk.OFFSETS[i], local)
        msgs.append(osc_message("/VMC/Ext/Bone/Pos", bone, *p, *q))
    return msgs


class VmcSender:
    """Sends one OSC bundle per tick over UDP (never blocks; send errors are counted, not raised)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT):
        self.address = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = 0
        self.errors = 0

    @classmethod
    def from_spec(cls, spec: str) -> "VmcSender":
        """``HOST:PORT``, ``:PORT`` or ``HOST``."""
        host, _, port = spec.rpartition(":") if ":" in spec else (spec, "", str(DEFAULT_PORT))
        try:
            return cls(host or "127.0.0.1", int(port))
        except ValueError:
            raise ValueError(f"--vmc {spec!r}: expected HOST:PORT") from None

    def send(self, body_pos: np.ndarray, body_quat: np.ndarray, time_s: float) -> None:
        try:
            self.sock.sendto(osc_bundle(vmc_messages(body_pos, body_quat, time_s)), self.address)
            self.sent += 1
        except OSError:
            self.errors += 1

    def close(self) -> None:
        self.sock.close()
