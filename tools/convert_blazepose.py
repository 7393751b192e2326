"""One-off conversion of MediaPipe's BlazePose models (tflite) to ONNX.

This is a *tool*, not part of the runtime. It needs TensorFlow and tf2onnx, which are never
project dependencies; run it from a throwaway virtual environment::

    python3 -m venv /work/venv-convert
    /work/venv-convert/bin/pip install tensorflow-cpu tf2onnx onnx onnxruntime
    mkdir -p /tmp/mp && (cd /tmp/mp && pip download --no-deps mediapipe==0.10.21)
    /work/venv-convert/bin/python tools/convert_blazepose.py \
        --wheel /tmp/mp/mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl \
        --out runtime/models/blazepose

With ``--extract-tflite DIR`` it only copies the original tflite files (the parity tests' reference,
run there through ai-edge-litert). It writes ``pose_detection.onnx`` and ``pose_landmark_full.onnx`` (float32, NHWC input, same
input/output names as the tflite files) and prints the largest output difference between the
ONNX model on onnxruntime and the tflite model on TensorFlow Lite's interpreter.

Why the detector needs a rewrite first
--------------------------------------
``pose_detection.tflite`` stores 38 of its 1x1 convolution kernels as *sparse* float16 tensors
(TFLite ``SparsityParameters``: dense outer dimensions, CSR along the input-channel axis) that are
expanded at run time by ``DENSIFY`` and then ``DEQUANTIZE`` (fp16 → fp32) ops. tf2onnx reads the
sparse value buffer as if it were dense and fails with ``cannot reshape array of size 96 into
shape (16,1,1,24)``. This script therefore rewrites the flatbuffer before converting: every
``DEQUANTIZE`` whose input is a constant (directly, or through ``DENSIFY``) is evaluated here —
densified from the CSR metadata and cast to float32 — and its output tensor becomes a plain float32
constant; the ``DENSIFY``/``DEQUANTIZE`` operators are removed. Each densified kernel is checked
against the value TensorFlow Lite's own interpreter computes for it. The landmark model gets the same
rewrite (its fp16 weights are dense), which makes the ONNX graph free of Cast nodes.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MODELS = {
    "pose_detection": "mediapipe/modules/pose_detection/pose_detection.tflite",
    "pose_landmark_full": "mediapipe/modules/pose_landmark/pose_landmark_full.tflite",
}
# Outputs removed from the ONNX graphs (with the nodes only they need). The landmark model's
# segmentation head (Identity_2, 256 x 256 mask) costs about half of its run time and the runtime
# does not use it.
DROP_OUTPUTS = {"pose_landmark_full": ("Identity_2",)}


@dataclass
class ConvertConfig:
    wheel: Path
    """Path to mediapipe-0.10.21-*.whl (from ``pip download --no-deps mediapipe==0.10.21``)."""
    out: Path
    """Output folder for the .onnx files."""
    opset: int = 17
    """ONNX opset passed to tf2onnx."""


def _schema():
    from tensorflow.lite.python import schema_py_generated as schema

    return schema


def _vector_values(vec) -> np.ndarray:
    """Values of a flatbuffer Int32Vector/Uint16Vector/Uint8Vector union member."""
    return np.asarray(vec.values, dtype=np.int64)


def densify(values: np.ndarray, shape: list[int], sparsity) -> np.ndarray:
    """Expand a TFLite sparse tensor (no block map, identity traversal order) to dense.

    ``dimMetadata[d]`` is DENSE (format 0, ``denseSize`` entries) or SPARSE_CSR (format 1, with
    ``arraySegments``/``arrayIndices``). Walks the dimensions in order, keeping for every partial
    index its position in the segment arrays, exactly as TFLite's format converter does.
    """
    if sparsity.blockMap is not None and len(sparsity.blockMap) > 0:
        raise ValueError("block-sparse tensors are not supported by this converter")
    order = list(sparsity.traversalOrder)
    if order != list(range(len(shape))):
        raise ValueError(f"traversal order {order} is not the identity; unsupported")
    dense = np.zeros(int(np.prod(shape)), dtype=values.dtype)
    # Each entry: (flat dense offset so far, position in the current level's sparse arrays)
    frontier = [(0, 0)]
    for d, meta in enumerate(sparsity.dimMetadata):
        stride = int(np.prod(shape[d + 1 :]))
        nxt = []
        if meta.format == 0:  # DENSE
            for off, pos in frontier:
                for i in range(meta.denseSize):
                    nxt.append((off + i * stride, pos * meta.denseSize + i))
        elif meta.format == 1:  # SPARSE_CSR
            seg = _vector_values(meta.arraySegments)
            idx = _vector_values(meta.arrayIndices)
            for off, pos in frontier:
                for k in range(seg[pos], seg[pos + 1]):
                    nxt.append((off + int(idx[k]) * stride, k))
        else:
            raise ValueError(f"unknown dimension format {meta.format} in dimension {d}")
        frontier = nxt
    if len(frontier) != values.size:
        raise ValueError(f"sparse metadata addresses {len(frontier)} values, buffer holds {values.size}")
    for (off, _), v in zip(frontier, values):
        dense[off] = v
    return dense.reshape(shape)


def _tensor_array(model, tensor) -> np.ndarray:
    schema = _schema()
    dtypes = {schema.TensorType.FLOAT16: np.float16, schema.TensorType.FLOAT32: np.float32,
              schema.TensorType.INT32: np.int32}
    if tensor.type not in dtypes:
        raise ValueError(f"tensor {tensor.name!r}: unsupported constant type {tensor.type}")
    raw = np.asarray(model.buffers[tensor.buffer].data, dtype=np.uint8).tobytes()
    values = np.frombuffer(raw, dtype=dtypes[tensor.type])
    shape = [int(s) for s in tensor.shape]
    if tensor.sparsity is not None:
        return densify(values, shape, tensor.sparsity)
    return values.reshape(shape)


def _prune_unused_tensors(sg) -> None:
    """Drop tensors no operator uses (the now orphaned fp16/sparse originals) and renumber.

    tf2onnx parses every tensor that has a buffer, used or not, so the sparse originals must go.
    """
    used = sorted({i for op in sg.operators for i in list(op.inputs) + list(op.outputs) if i >= 0}
                  | set(int(i) for i in sg.inputs) | set(int(i) for i in sg.outputs))
    remap = {old: new for new, old in enumerate(used)}
    sg.tensors = [sg.tensors[i] for i in used]
    for op in sg.operators:
        op.inputs = [remap[i] if i >= 0 else i for i in op.inputs]
        op.outputs = [remap[i] for i in op.outputs]
    sg.inputs = [remap[int(i)] for i in sg.inputs]
    sg.outputs = [remap[int(i)] for i in sg.outputs]


def fold_constant_dequantize(tflite_bytes: bytes) -> tuple[bytes, dict[str, np.ndarray]]:
    """Replace DEQUANTIZE(const) and DEQUANTIZE(DENSIFY(const)) by float32 constants.

    Returns the rewritten flatbuffer and the folded weights by tensor name (for verification).
    """
    import flatbuffers

    schema = _schema()
    model = schema.ModelT.InitFromPackedBuf(tflite_bytes, 0)
    op_names = {v: k for k, v in vars(schema.BuiltinOperator).items() if not k.startswith("_")}

    def opname(op) -> str:
        oc = model.operatorCodes[op.opcodeIndex]
        return op_names[max(oc.builtinCode, oc.deprecatedBuiltinCode)]

    folded: dict[str, np.ndarray] = {}
    for sg in model.subgraphs:
        producer = {o: op for op in sg.operators for o in op.outputs}
        remove: set[int] = set()
        for op in sg.operators:
            if opname(op) != "DEQUANTIZE":
                continue
            src = sg.tensors[op.inputs[0]]
            chain = [op]
            if model.buffers[src.buffer].data is None and op.inputs[0] in producer:
                dens = producer[op.inputs[0]]
                if opname(dens) != "DENSIFY":
                    continue  # a run-time dequantize of an activation: keep it
                chain.append(dens)
                src = sg.tensors[dens.inputs[0]]
            if model.buffers[src.buffer].data is None:
                continue
            value = _tensor_array(model, src).astype(np.float32)
            out = sg.tensors[op.outputs[0]]
            buf = schema.BufferT()
            buf.data = np.frombuffer(value.tobytes(), dtype=np.uint8)
            model.buffers.append(buf)
            out.buffer = len(model.buffers) - 1
            out.type = schema.TensorType.FLOAT32
            folded[out.name.decode()] = value
            remove.update(id(o) for o in chain)
        sg.operators = [op for op in sg.operators if id(op) not in remove]
        _prune_unused_tensors(sg)
    builder = flatbuffers.Builder(len(tflite_bytes) * 2)
    builder.Finish(model.Pack(builder), file_identifier=b"TFL3")
    return bytes(builder.Output()), folded


def check_folded_against_interpreter(tflite_bytes: bytes, folded: dict[str, np.ndarray]) -> float:
    """Max |difference| between our folded weights and TFLite's own DENSIFY/DEQUANTIZE outputs."""
    import tensorflow as tf

    interp = tf.lite.Interpreter(
        model_content=tflite_bytes,
        experimental_op_resolver_type=tf.lite.experimental.OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES,
        experimental_preserve_all_tensors=True,
    )
    interp.allocate_tensors()
    inp = interp.get_input_details()[0]
    interp.set_tensor(inp["index"], np.zeros(inp["shape"], np.float32))
    interp.invoke()
    by_name = {d["name"]: d["index"] for d in interp.get_tensor_details()}
    worst = 0.0
    for name, value in folded.items():
        ref = interp.get_tensor(by_name[name])
        if ref.shape != value.shape:
            raise RuntimeError(f"{name}: folded shape {value.shape} != interpreter shape {ref.shape}")
        worst = max(worst, float(np.max(np.abs(ref - value))))
    return worst


def drop_outputs(onnx_path: Path, names: tuple[str, ...]) -> None:
    """Rewrite the ONNX file without the given graph outputs (dead nodes pruned)."""
    import onnx
    from onnx.utils import Extractor

    model = onnx.load(str(onnx_path))
    outputs = [o.name for o in model.graph.output]
    missing = [n for n in names if n not in outputs]
    if missing:
        raise RuntimeError(f"{onnx_path}: outputs {missing} not in {outputs}")
    inputs = [i.name for i in model.graph.input]
    sub = Extractor(model).extract_model(inputs, [o for o in outputs if o not in names])
    onnx.checker.check_model(sub)
    onnx.save(sub, str(onnx_path))


def compare_onnx_tflite(tflite_bytes: bytes, onnx_path: Path, seed: int = 0) -> float:
    import onnxruntime as ort
    import tensorflow as tf

    interp = tf.lite.Interpreter(model_content=tflite_bytes)
    interp.allocate_tensors()
    inp = interp.get_input_details()[0]
    x = np.random.default_rng(seed).uniform(0, 1, inp["shape"]).astype(np.float32)
    interp.set_tensor(inp["index"], x)
    interp.invoke()
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {sess.get_inputs()[0].name: x})))
    worst = 0.0
    for d in interp.get_output_details():
        if d["name"] not in outs:
            continue  # dropped on purpose (DROP_OUTPUTS)
        ref = interp.get_tensor(d["index"])
        got = outs[d["name"]]
        worst = max(worst, float(np.max(np.abs(ref - got)) / max(1.0, float(np.max(np.abs(ref))))))
    return worst


def convert(cfg: ConvertConfig) -> None:
    import tf2onnx

    if not cfg.wheel.is_file():
        raise FileNotFoundError(f"mediapipe wheel not found: {cfg.wheel}")
    cfg.out.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(cfg.wheel) as zf:
        names = set(zf.namelist())
        for stem, member in MODELS.items():
            if member not in names:
                raise FileNotFoundError(f"{member} not in {cfg.wheel}")
            original = zf.read(member)
            print(f"{stem}: {member} ({len(original)} bytes, sha256 {hashlib.sha256(original).hexdigest()[:16]})")
            rewritten, folded = fold_constant_dequantize(original)
            err = check_folded_against_interpreter(original, folded)
            print(f"  folded {len(folded)} fp16 constants; max |ours - TFLite DENSIFY/DEQUANTIZE| = {err:.3g}")
            if err > 0:
                raise RuntimeError(f"{stem}: folded weights differ from TFLite's by {err}")
            with tempfile.TemporaryDirectory() as tmp:
                tfl = Path(tmp) / f"{stem}.tflite"
                tfl.write_bytes(rewritten)
                onnx_path = cfg.out / f"{stem}.onnx"
                tf2onnx.convert.from_tflite(str(tfl), opset=cfg.opset, output_path=str(onnx_path))
            if stem in DROP_OUTPUTS:
                drop_outputs(onnx_path, DROP_OUTPUTS[stem])
                print(f"  removed outputs {', '.join(DROP_OUTPUTS[stem])} and the nodes only they need")
            rel = compare_onnx_tflite(original, onnx_path)
            print(f"  wrote {onnx_path} ({onnx_path.stat().st_size} bytes); max output diff vs tflite (relative to max(1, max abs output)) = {rel:.2e}")
            if rel > 1e-3:
                raise RuntimeError(f"{stem}: ONNX output differs from tflite by {rel:.3g} (relative)")


def extract_tflite(wheel: Path, out: Path) -> None:
    """Copy the original tflite files out of the wheel (reference models for parity tests)."""
    if not wheel.is_file():
        raise FileNotFoundError(f"mediapipe wheel not found: {wheel}")
    out.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(wheel) as zf:
        for stem, member in MODELS.items():
            target = out / f"{stem}.tflite"
            target.write_bytes(zf.read(member))
            print(f"wrote {target}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--wheel", type=Path, required=True, help="mediapipe==0.10.21 wheel file")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "runtime/models/blazepose")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--extract-tflite", type=Path, metavar="DIR",
                   help="only copy the two original .tflite files to DIR (for the parity tests, which read "
                        "PHYSHMR_BLAZEPOSE_TFLITE or ~/.cache/physhmr/blazepose_tflite); needs no TensorFlow")
    a = p.parse_args(argv)
    if a.extract_tflite is not None:
        extract_tflite(a.wheel, a.extract_tflite)
        return 0
    convert(ConvertConfig(wheel=a.wheel, out=a.out, opset=a.opset))
    return 0


if __name__ == "__main__":
    sys.exit(main())
