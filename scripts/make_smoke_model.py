"""Writes scorer/tests/data/add_one.onnx: y = x + 1 on a dynamic f32 vector.

The foundation smoke test loads it through ONNX Runtime to prove the native library is found
and runs. Regenerate with `.venv/bin/python scripts/make_smoke_model.py`.
"""
import pathlib

import onnx
from onnx import TensorProto, helper

root = pathlib.Path(__file__).resolve().parent.parent
x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n"])
y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n"])
one = helper.make_tensor("one", TensorProto.FLOAT, [1], [1.0])
graph = helper.make_graph([helper.make_node("Add", ["x", "one"], ["y"])], "add_one", [x], [y], [one])
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="nrseg-smoke")
model.ir_version = 8
onnx.checker.check_model(model)
out = root / "scorer" / "tests" / "data" / "add_one.onnx"
out.write_bytes(model.SerializeToString())
print(f"wrote {out} ({out.stat().st_size} bytes)")
