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


def make_student_bundle(folder: Path, hidden: int = 4, bias: float = 0.0) -> Path:
    """A student bundle: a real ONNX encoder (x, h0 -> feature, root_rot_next, root_rot, local_rot, h;
    the CausalEncoder contract, linear in x) and a linear student policy on the STUDENT observation."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from physhmr.policies.bundle import write_manifest

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    D = 119
    ident6 = np.array([1, 0, 0, 0, 1, 0], np.float32)
    outs = {"feature": (obs_spec.FEATURE_DIM, np.zeros(obs_spec.FEATURE_DIM, np.float32), 0.01),
            "root_rot_next": (6, ident6, 0.0), "root_rot": (6, ident6, 0.0),
            "local_rot": (sk.NUM_JOINTS * 6, np.tile(ident6, sk.NUM_JOINTS), 0.0)}
    nodes, inits = [], []
    for name, (n, b, scale) in outs.items():
        inits += [numpy_helper.from_array((rng.normal(size=(D, n)) * scale).astype(np.float32), f"W_{name}"),
                  numpy_helper.from_array(b, f"b_{name}")]
        nodes += [helper.make_node("MatMul", ["x", f"W_{name}"], [f"m_{name}"]),
                  helper.make_node("Add", [f"m_{name}", f"b_{name}"], [name])]
    nodes.append(helper.make_node("Identity", ["h0"], ["h"]))
    g = helper.make_graph(nodes, "encoder", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, D]),
                                             helper.make_tensor_value_info("h0", TensorProto.FLOAT, [1, 1, hidden])],
                          [helper.make_tensor_value_info(k, TensorProto.FLOAT, None) for k in
                           ("feature", "root_rot_next", "root_rot", "local_rot", "h")], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    for k, v in {"encoder_input_version": 1, "input_dim": D, "hidden": hidden, "layers": 1,
                 "feature_dim": obs_spec.FEATURE_DIM}.items():
        p = m.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.save(m, str(folder / "encoder.onnx"))
    W = (rng.normal(size=(obs_spec.STUDENT.size, sk.NUM_HINGES)) * 1e-3).astype(np.float32)
    b = np.full(sk.NUM_HINGES, bias, np.float32)
    # start near the skeleton's action offset: a = 0 is the middle of every joint range
    g2 = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["wx"]), helper.make_node("Add", ["wx", "b"], ["y"]),
         helper.make_node("Clip", ["y", "lo", "hi"], ["actions"])], "student",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", obs_spec.STUDENT.size])],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["batch", sk.NUM_HINGES])],
        [numpy_helper.from_array(W, "W"), numpy_helper.from_array(b, "b"),
         numpy_helper.from_array(np.array(-1.0, np.float32), "lo"), numpy_helper.from_array(np.array(1.0, np.float32), "hi")])
    m2 = helper.make_model(g2, opset_imports=[helper.make_opsetid("", 17)])
    m2.ir_version = 8
    onnx.save(m2, str(folder / "policy.onnx"))
    write_manifest(folder, "student", "absolute", {"policy": "policy.onnx", "encoder": "encoder.onnx"},
                   {"policy": ["student"]})
    return folder
