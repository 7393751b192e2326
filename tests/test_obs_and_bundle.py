"""Observation spec/builders and the policy-bundle loader."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from physhmr.policies.bundle import BundleError, load_bundle, write_manifest
from physhmr.sim import obs_spec, skeleton as sk
from physhmr.sim.observations import BodyState, amp_frame, check_layout, self_obs, task_obs, teacher_obs
from physhmr.sim.rotations import quat_from_axis, quat_mul, quat_rotate
from physhmr.sim.shadow import VecShadowSim


def _state(seed=0, n=3):
    rng = np.random.default_rng(seed)
    v = VecShadowSim(n)
    v.reset(None, rng.normal(0, 1, (n, 3)) + [0, 0, 1], rng.normal(size=(n, 4)), rng.uniform(-0.5, 0.5, (n, 69)),
            root_linvel=rng.normal(size=(n, 3)), root_angvel=rng.normal(size=(n, 3)))
    v.step(v.hinge_pos)
    return BodyState.from_sim(v)


def test_sizes_match_spec():
    s = _state()
    assert self_obs(s).shape == (3, 358)
    assert task_obs(s, s).shape == (3, 576)
    assert teacher_obs(s, s).shape == (3, obs_spec.TEACHER.size)
    check_layout("teacher", teacher_obs(s, s))
    with pytest.raises(ValueError, match="teacher"):
        check_layout("teacher", np.zeros((1, 10)))
    assert obs_spec.STUDENT.size == 358 + obs_spec.FEATURE_DIM + 6 + 36 + 12


def test_self_obs_hand_computed_root_height_and_local_pos():
    s = _state()
    o = self_obs(s)
    sl = obs_spec.SELF.slices()
    np.testing.assert_allclose(o[:, sl["root_height"]][:, 0], s.body_pos[:, 0, 2], rtol=1e-6)
    # a body's heading-frame position has the same norm as its world offset from the root
    rel = s.body_pos[:, 1:] - s.body_pos[:, :1]
    loc = o[:, sl["body_pos"]].reshape(3, 23, 3)
    np.testing.assert_allclose(np.linalg.norm(loc, axis=-1), np.linalg.norm(rel, axis=-1), rtol=1e-5, atol=1e-6)


def test_obs_invariant_under_world_yaw_and_translation():
    s = _state(1)
    q = np.broadcast_to(quat_from_axis("z", 0.9), (3, 24, 4))
    shift = np.array([2.0, -1.0, 0.0])
    t = BodyState(quat_rotate(q, s.body_pos) + shift, quat_mul(q, s.body_quat), quat_rotate(q, s.body_vel),
                  quat_rotate(q, s.body_angvel))
    np.testing.assert_allclose(self_obs(s), self_obs(t), atol=2e-5)
    r = _state(2)
    r2 = BodyState(quat_rotate(q, r.body_pos) + shift, quat_mul(q, r.body_quat), quat_rotate(q, r.body_vel),
                   quat_rotate(q, r.body_angvel))
    np.testing.assert_allclose(task_obs(s, r), task_obs(t, r2), atol=2e-5)


def test_task_obs_zero_diff_when_reference_equals_sim():
    s = _state()
    o = task_obs(s, s)
    sl = obs_spec.TASK.slices()
    assert np.abs(o[:, sl["diff_body_pos"]]).max() < 1e-6
    ident6 = np.tile([1, 0, 0, 0, 1, 0], 24)
    np.testing.assert_allclose(o[:, sl["diff_body_rot"]], np.broadcast_to(ident6, (3, 144)), atol=1e-6)


def test_amp_frame_size():
    v = VecShadowSim(2)
    f = amp_frame(v.body_pos, v.body_quat, v.body_vel, v.body_angvel, v.hinge_pos, v.hinge_vel)
    assert f.shape == (2, obs_spec.AMP_FRAME.size)


# ----------------------------------------------------------------------------- bundles

def _onnx_identity(path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper
    x = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [None, 934])
    y = helper.make_tensor_value_info("actions", TensorProto.FLOAT, [None, 934])
    g = helper.make_graph([helper.make_node("Identity", ["obs"], ["actions"])], "g", [x], [y])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))


@pytest.fixture()
def bundle_dir(tmp_path):
    d = tmp_path / "b"
    d.mkdir()
    _onnx_identity(d / "policy.onnx")
    write_manifest(d, "teacher", "residual", {"policy": "policy.onnx"}, {"policy": ["teacher"]},
                   extra={"data": {"licence": "CC BY-NC 4.0"}})
    return d


def test_bundle_loads_and_runs(bundle_dir):
    b = load_bundle(bundle_dir, kind="teacher")
    sess = b.session("policy")
    x = np.random.default_rng(0).normal(size=(2, 934)).astype(np.float32)
    np.testing.assert_array_equal(sess.run(None, {"obs": x})[0], x)
    assert b.action_mode == "residual"
    np.testing.assert_allclose(b.action_scale, sk.ACTION_SCALE)


def _edit(d, fn):
    m = json.loads((d / "manifest.json").read_text())
    fn(m)
    (d / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("field,edit", [
    ("obs_spec_version", lambda m: m.__setitem__("obs_spec_version", 99)),
    ("obs_spec_hash", lambda m: m.__setitem__("obs_spec_hash", "deadbeef")),
    ("physics_spec_version", lambda m: m.__setitem__("physics_spec_version", 0)),
    ("joint_names", lambda m: m["joint_names"].reverse()),
    ("dt", lambda m: m.__setitem__("dt", 0.02)),
    ("action.mode", lambda m: m["action"].__setitem__("mode", "torque")),
    ("action.scale", lambda m: m["action"].__setitem__("scale", [1.0] * 69)),
    ("kind", lambda m: m.__setitem__("kind", "critic")),
    ("files.policy.path", lambda m: m["files"]["policy"].__setitem__("path", "nope.onnx")),
])
def test_bundle_refusals_name_the_field(bundle_dir, field, edit):
    _edit(bundle_dir, edit)
    with pytest.raises(BundleError, match=field.replace(".", r"\.")):
        load_bundle(bundle_dir)


def test_bundle_of_an_earlier_physics_spec_named_in_loads_versions_loads(bundle_dir):
    from physhmr.sim.physics_spec import PHYSICS_SPEC
    assert PHYSICS_SPEC.version not in PHYSICS_SPEC.loads_versions
    for v in PHYSICS_SPEC.loads_versions:
        _edit(bundle_dir, lambda m: m.__setitem__("physics_spec_version", v))
        assert load_bundle(bundle_dir).manifest["physics_spec_version"] == v
    _edit(bundle_dir, lambda m: m.__setitem__("physics_spec_version", PHYSICS_SPEC.version + 1))
    with pytest.raises(BundleError, match="physics_spec_version"):
        load_bundle(bundle_dir)


def test_bundle_refuses_altered_file_and_missing_manifest(bundle_dir, tmp_path):
    with open(bundle_dir / "policy.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match="sha256"):
        load_bundle(bundle_dir)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BundleError, match="no manifest.json"):
        load_bundle(empty)
    with pytest.raises(BundleError, match="not a folder"):
        load_bundle(tmp_path / "missing")
    (empty / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(empty)


def test_bundle_wrong_kind(bundle_dir):
    with pytest.raises(BundleError, match="kind"):
        load_bundle(bundle_dir, kind="student")


def test_missing_field(bundle_dir):
    _edit(bundle_dir, lambda m: m.pop("physics_spec_version"))
    with pytest.raises(BundleError, match="lacks field 'physics_spec_version'"):
        load_bundle(bundle_dir)
    shutil.rmtree(bundle_dir)
