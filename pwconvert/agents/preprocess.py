"""The declared preprocessing (pwconvert/manifest/preprocess.py) as ONNX, composed in front of the agent's graph.

The graph takes the environment's observations (float32; the bundle casts uint8 frames to float in front of it) and
gives what the agent takes. Composing it before the agent's graph (`obs -> z, output`) and encoder, whatever the
checkpoint format was, makes the black box take raw observations everywhere: collection, the split check, export,
evaluation. Resizing is two matrix products with cv2.resize's weights, so no Resize-operator variant decides them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from pwconvert.agents.blackbox import BlackBox
from pwconvert.agents.onnx_graph import rename_tensor
from pwconvert.agents.torch_onnx import IR_VERSION, OPSET
from pwconvert.manifest.preprocess import Plan, resize_matrix
from pwconvert.runtime.sessions import make_session, run_chunked

PREFIX = "pwconvert_pre_"
AGENT_INPUT = PREFIX + "agent_obs"


class _Builder:
    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self.count = 0

    def name(self, what: str) -> str:
        self.count += 1
        return f"{PREFIX}{self.count}_{what}"

    def const(self, value: np.ndarray, what: str) -> str:
        name = self.name(what)
        self.initializers.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def op(self, op: str, inputs: list[str], output: str | None = None, **attrs) -> str:
        output = output or self.name(op.lower())
        self.nodes.append(helper.make_node(op, inputs, [output], name=self.name(op), **attrs))
        return output

    def round_uint8(self, x: str) -> str:
        """Round half up and saturate to [0, 255], as cv2's fixed-point uint8 arithmetic does."""
        x = self.op("Floor", [self.op("Add", [x, self.const(np.float32(0.5), "half")])])
        return self.op("Clip", [x, self.const(np.float32(0), "zero"), self.const(np.float32(255), "max")])


def preprocess_graph(plan: Plan) -> onnx.ModelProto:
    """obs (float32, [batch, *raw]) -> AGENT_INPUT (float32, [batch, *view]): the declared steps, then the order."""
    b = _Builder()
    lead = 2 if plan.stack is not None else 1  # batch (and stack) axes before the frame's own
    x = "obs"
    for step in plan.steps:
        if step.kind == "grayscale":
            # (..., 3) @ (3, 1), then drop the axis: onnxruntime is 15x slower with a 1-D weight vector or Mul + ReduceSum
            weighted = b.op("MatMul", [x, b.const(np.asarray(step.value["weights"], np.float32).reshape(3, 1), "weights")])
            x = b.op("Squeeze", [weighted, b.const(np.array([-1], np.int64), "channel")])
        elif step.kind == "crop":
            v = step.value
            starts = [int(v.get("top", 0)), int(v.get("left", 0))]
            ends = [step.before[0] - int(v.get("bottom", 0)), step.before[1] - int(v.get("right", 0))]
            x = b.op("Slice", [x, b.const(np.array(starts, np.int64), "starts"), b.const(np.array(ends, np.int64), "ends"),
                               b.const(np.array([lead, lead + 1], np.int64), "axes")])
        elif step.kind == "resize":
            method = step.value.get("method", "bilinear")
            rows = resize_matrix(step.before[0], step.after[0], method).astype(np.float32)
            cols = resize_matrix(step.before[1], step.after[1], method).T.astype(np.float32)
            channels = len(step.before) == 3
            if channels:  # (..., H, W, C) -> (..., C, H, W)
                x = b.op("Transpose", [x], perm=[*range(lead), lead + 2, lead, lead + 1])
            x = b.op("MatMul", [b.op("MatMul", [b.const(rows, "rows"), x]), b.const(cols, "cols")])
            if channels:
                x = b.op("Transpose", [x], perm=[*range(lead), lead + 1, lead + 2, lead])
        elif step.kind == "reshape":
            x = b.op("Reshape", [x, b.const(np.array([0] * lead + list(step.after), np.int64), "shape")])
        elif step.kind == "transpose":
            x = b.op("Transpose", [x], perm=[*range(lead), *(lead + int(a) for a in step.value)])
        elif step.kind == "scale":
            x = b.op("Mul", [x, b.const(np.float32(step.value), "scale")])
        if step.rounds:
            x = b.round_uint8(x)
    if plan.stack is not None and plan.stack.order == "newest_first":
        x = b.op("Gather", [x, b.const(np.arange(plan.stack.frames - 1, -1, -1, dtype=np.int64), "newest_first")], axis=1)
    b.op("Identity", [x], AGENT_INPUT)
    graph = helper.make_graph(
        b.nodes, "pwconvert_preprocess",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", *plan.raw.shape])],
        [helper.make_tensor_value_info(AGENT_INPUT, TensorProto.FLOAT, ["batch", *plan.view.shape])],
        b.initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="pwconvert")
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    return model


def compose(pre: onnx.ModelProto, model: onnx.ModelProto) -> onnx.ModelProto:
    """`model` (input `obs`) with `pre` in front of it: the result takes `pre`'s input, also named `obs`."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    initializers = {t.name for t in graph.initializer}
    inputs = [i for i in graph.input if i.name not in initializers]
    rename_tensor(graph, inputs[0].name, AGENT_INPUT)
    kept = [i for i in graph.input if i.name != AGENT_INPUT]
    del graph.input[:]
    graph.input.extend([*pre.graph.input, *kept])
    nodes = [*pre.graph.node, *graph.node]
    del graph.node[:]
    graph.node.extend(nodes)
    graph.initializer.extend(pre.graph.initializer)
    return out


def view_function(plan: Plan) -> Callable[[np.ndarray], np.ndarray]:
    """Raw observations (a batch) -> what the agent sees, with onnxruntime (the same graph the bundle runs)."""
    session = make_session(preprocess_graph(plan).SerializeToString())
    return lambda obs: run_chunked(session, [AGENT_INPUT], obs)[0]


def agent_view(plan: Plan, state: np.ndarray) -> np.ndarray:
    """One raw observation as the agent sees it (for prototype pictures)."""
    return view_function(plan)(np.asarray(state)[None])[0]


def with_preprocessing(black_box: BlackBox, plan: Plan) -> BlackBox:
    """The black box taking raw observations: the declared preprocessing runs in front of its graph and encoder."""
    pre = preprocess_graph(plan)
    split = replace(black_box.split, encoder=compose(pre, black_box.split.encoder), graph=compose(pre, black_box.split.graph))
    view = view_function(plan)
    reference = black_box.reference
    details = {**black_box.details, "env_preprocess": plan.describe()}
    extra = {}
    other = getattr(black_box, "other_batchnorm", None)  # every function of observations takes raw ones too
    if other is not None:
        extra["other_batchnorm"] = lambda obs: other(view(obs))
    return replace(
        black_box, split=split, reference=lambda obs: reference(view(obs)), observation_space=plan.raw,
        details=details, _session=None, _sizes=None, **extra,
    )
