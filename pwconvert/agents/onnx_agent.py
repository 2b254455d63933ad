"""ONNX black boxes: the graph is split at its final linear layer (or agent.latent) and its encoder reused as it is.

The graph's single input is renamed `obs` (the bundle's contract), its opset raised to pwconvert's when older,
and its batch axis made dynamic; the full graph, run by onnxruntime, is the reference the split is checked on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import version_converter

from pwconvert.agents.blackbox import BlackBox, split_agent
from pwconvert.agents.formats import LoadRequest
from pwconvert.agents.onnx_graph import rename_tensor
from pwconvert.agents.torch_onnx import IR_VERSION, OPSET
from pwconvert.errors import AgentError
from pwconvert.runtime.integrity import sha256_file
from pwconvert.runtime.sessions import make_session


def _prepare(model: onnx.ModelProto, path: Path) -> onnx.ModelProto:
    initializers = {t.name for t in model.graph.initializer}
    inputs = [i for i in model.graph.input if i.name not in initializers]
    if len(inputs) != 1:
        raise AgentError(f"{path}: the graph has {len(inputs)} inputs ({', '.join(i.name for i in inputs)}); pwconvert needs one, the observation.")
    if inputs[0].type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
        found = onnx.TensorProto.DataType.Name(inputs[0].type.tensor_type.elem_type)
        raise AgentError(f"{path}: the graph's input '{inputs[0].name}' is {found}; pwconvert needs float32 observations. Export the agent with a float input.")
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), OPSET)
    if opset > OPSET:
        raise AgentError(f"{path}: the graph uses ONNX opset {opset}; pwconvert builds bundles at opset {OPSET}. Export the agent at opset {OPSET} or lower.")
    if opset < OPSET:
        try:
            model = version_converter.convert_version(model, OPSET)
        except Exception as exc:  # noqa: BLE001 - the converter raises several types
            raise AgentError(f"{path}: cannot convert the graph from opset {opset} to {OPSET} ({exc}). Export it at opset {OPSET}.") from exc
    model.ir_version = max(model.ir_version, IR_VERSION)
    if inputs[0].name != "obs":
        rename_tensor(model.graph, inputs[0].name, "obs")
    batch = model.graph.input[[i.name for i in model.graph.input].index("obs")].type.tensor_type.shape.dim[0]
    batch.Clear()
    batch.dim_param = "batch"
    return model


def load_onnx(request: LoadRequest) -> BlackBox:
    path, spec, observation = request.path, request.spec, request.observation
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # noqa: BLE001 - protobuf and external-data errors
        raise AgentError(f"{path}: cannot be read as ONNX ({exc}).") from exc
    model = _prepare(model, path)
    dims = [d.dim_value or None for d in model.graph.input[0].type.tensor_type.shape.dim[1:]]
    if observation is not None and tuple(dims) != observation.shape and None not in dims:
        raise AgentError(f"{path}: the graph takes observations of shape {tuple(dims)}; the environment's have shape {observation.shape}.")
    try:
        session = make_session(model.SerializeToString())
    except Exception as exc:  # noqa: BLE001 - onnxruntime's Fail/InvalidGraph
        raise AgentError(f"{path}: onnxruntime cannot load the graph ({exc}).") from exc
    outputs = [o.name for o in model.graph.output]
    if spec.output is not None and not 0 <= spec.output < len(outputs):
        raise AgentError(f"{path}: agent.output is {spec.output}, but the graph has {len(outputs)} output{'s' if len(outputs) > 1 else ''} ({', '.join(outputs)}). Use an index in 0..{len(outputs) - 1}.")
    probe = np.zeros((2, *(observation.shape if observation else [d or 1 for d in dims])), np.float32)
    if spec.output is None and len(outputs) > 1:
        try:
            shapes = ", ".join(f"{k}: {name} {tuple(value.shape)}" for k, (name, value) in enumerate(zip(outputs, session.run(outputs, {"obs": probe}))))
        except Exception:  # noqa: BLE001 - the batch check below says what is wrong with the graph
            shapes = ", ".join(f"{k}: {name}" for k, name in enumerate(outputs))
        raise AgentError(
            f"{path}: the graph has {len(outputs)} outputs ({shapes}); pwconvert needs to know which one the action comes "
            "from. Set agent.output: N to that output's index (and, if another output is the latent, agent.latent: {output: M})."
        )
    output = outputs[spec.output or 0]

    def reference(obs: np.ndarray) -> np.ndarray:
        try:
            return session.run([output], {"obs": np.ascontiguousarray(obs, dtype=np.float32)})[0]
        except Exception as exc:  # noqa: BLE001 - e.g. a batch size fixed inside the graph
            raise AgentError(f"{path}: the graph fails on a batch of {len(obs)} observations ({exc}). Export it with a dynamic batch axis.") from exc

    reference(probe)
    split = split_agent(model, spec.head, spec.latent, path, spec.output)
    return BlackBox("onnx", path, sha256_file(path), split, reference, details={"opset": str(OPSET)})
