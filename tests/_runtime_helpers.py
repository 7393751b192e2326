"""Helpers for the runtime tests: tiny real ONNX teacher bundles and synthetic sources."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from physhmr.sim import obs_spec
from physhmr.sim import skeleton as sk


def make_teacher_bundle(folder: Path, bias: float | np.ndarray = 0.0, weight_scale: float = 0.0,
                        multiplier: float = 0.2, seed: int = 0) -> Path:
    """A teacher bundle whose policy is actions = clip(W obs + b, -1, 1) (a real ONNX graph)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from physhmr.policies.bundle import write_manifest

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    W = (rng.normal(size=(obs_spec.TEACHER.size, sk.NUM_HINGES)) * weight_scale).astype(np.float32)
    b = np.broadcast_to(np.asarray(bias, np.float32), (sk.NUM_HINGES,)).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["wx"]), helper.make_node("Add", ["wx", "b"], ["y"]),
         helper.make_node("Clip", ["y", "lo", "hi"], ["actions"])],
        "teacher",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", obs_spec.TEACHER.size])],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["batch", sk.NUM_HINGES])],
        [numpy_helper.from_array(W, "W"), numpy_helper.from_array(b, "b"),
         numpy_helper.from_array(np.array(-1.0, np.float32), "lo"), numpy_helper.from_array(np.array(1.0, np.float32), "hi")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(folder / "policy.onnx"))
    write_manifest(folder, "teacher", "residual", {"policy": "policy.onnx"}, {"policy": ["teacher"]},
                   extra={"residual": {"base": "pd_ff", "multiplier": multiplier}})
    return folder


def synthetic(clip, realtime: bool = False):
    """(OpenedSource, SyntheticSource) of a clip seen by the demo's virtual camera, Kin = the clip."""
    from physhmr.runtime.pipeline import OpenedSource
    from physhmr.runtime.run_cli import demo_camera
    from physhmr.runtime.sources import SyntheticSource
    from physhmr.runtime.stages import ReferenceKin, SyntheticPoseStage, fixed_camera

    cam = demo_camera(clip)
    src = SyntheticSource(clip.site_pos, sk.SITE_NAMES, cam, rate=clip.fps, realtime=realtime)
    opened = OpenedSource(src, f"synthetic {clip.name}", SyntheticPoseStage(src),
                          fixed_camera(cam.K, cam.T_c2w, cam.size, "virtual"), kin=ReferenceKin(clip),
                          frames=clip.num_frames)
    return opened, src
