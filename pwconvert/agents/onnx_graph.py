"""Split an agent's ONNX graph at its final linear layer: `pi(s) = W f_enc(s) + b`.

Every checkpoint format is first turned into one ONNX graph (obs -> output); this module finds the linear
layers in it (Gemm, or MatMul with a constant weight and an optional Add of a constant bias), checks that the
graph's output is produced by one of them, and cuts out the encoder subgraph (obs -> z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import helper, numpy_helper

LATENT = "z"


@dataclass(frozen=True)
class LinearLayer:
    """One linear layer of the graph: `output = input @ weight.T + bias`."""

    name: str
    """The layer's module path where the exporter kept it (`head`, `pi.2`), else the ONNX node name."""
    input: str
    output: str
    weight: np.ndarray  # (out_features, in_features)
    bias: np.ndarray  # (out_features,)

    @property
    def shape(self) -> str:
        return f"{self.weight.shape[1]} -> {self.weight.shape[0]}"


def _constants(model: onnx.ModelProto) -> dict[str, np.ndarray]:
    values = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    return values


def _layer_name(weight_name: str, node: onnx.NodeProto) -> str:
    """`head.weight` -> `head`; exporters keep parameter names, which are module paths."""
    if weight_name.endswith(".weight"):
        return weight_name[: -len(".weight")]
    return node.name or weight_name


def linear_layers(model: onnx.ModelProto) -> list[LinearLayer]:
    """All linear layers with constant weights, in graph order."""
    consts = _constants(model)
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    layers = []
    for node in model.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "Gemm" and len(node.input) >= 2 and node.input[1] in consts and not attrs.get("transA", 0):
            w = consts[node.input[1]].astype(np.float32)
            w = (w if attrs.get("transB", 0) else w.T) * float(attrs.get("alpha", 1.0))
            bias = np.zeros(w.shape[0], np.float32)
            if len(node.input) > 2 and node.input[2]:
                if node.input[2] not in consts:
                    continue
                bias = np.broadcast_to(consts[node.input[2]] * float(attrs.get("beta", 1.0)), (w.shape[0],)).astype(np.float32)
            layers.append(LinearLayer(_layer_name(node.input[1], node), node.input[0], node.output[0], w, bias))
        elif node.op_type == "MatMul" and node.input[1] in consts and consts[node.input[1]].ndim == 2:
            w = consts[node.input[1]].T.astype(np.float32)
            output, bias = node.output[0], np.zeros(w.shape[0], np.float32)
            adds = [n for n in consumers.get(output, []) if n.op_type == "Add"]
            if len(consumers.get(output, [])) == 1 and adds:
                other = [i for i in adds[0].input if i != output]
                if other and other[0] in consts and consts[other[0]].size == w.shape[0]:
                    bias, output = consts[other[0]].reshape(-1).astype(np.float32), adds[0].output[0]
            layers.append(LinearLayer(_layer_name(node.input[1], node), node.input[0], output, w, bias))
    return layers


def producer_of(model: onnx.ModelProto, tensor: str) -> tuple[str, str]:
    """(op type, node name) of what produces `tensor`, looking through Identity nodes."""
    producers = {o: n for n in model.graph.node for o in n.output}
    node = producers.get(tensor)
    while node is not None and node.op_type == "Identity":
        tensor = node.input[0]
        node = producers.get(tensor)
    return ("graph input", tensor) if node is None else (node.op_type, node.name)


def resolve_identity(model: onnx.ModelProto, tensor: str) -> str:
    """The tensor an Identity chain ending in `tensor` starts from."""
    producers = {o: n for n in model.graph.node for o in n.output}
    while tensor in producers and producers[tensor].op_type == "Identity":
        tensor = producers[tensor].input[0]
    return tensor


def final_linear(model: onnx.ModelProto, layers: list[LinearLayer] | None = None) -> LinearLayer | None:
    """The linear layer that produces the graph's first output, or None if something else does."""
    output = resolve_identity(model, model.graph.output[0].name)
    return next((layer for layer in (layers if layers is not None else linear_layers(model)) if layer.output == output), None)


def extract_encoder(model: onnx.ModelProto, latent: str) -> onnx.ModelProto:
    """The subgraph from the observation input to `latent`, with its single output renamed `z`."""
    inputs = [i.name for i in model.graph.input if i.name not in {t.name for t in model.graph.initializer}]
    inferred = onnx.shape_inference.infer_shapes(model)
    if latent in inputs:  # the agent is a single linear layer: the latent is the observation itself
        sub = onnx.ModelProto()
        sub.CopyFrom(model)
        del sub.graph.node[:]
        del sub.graph.initializer[:]
        del sub.graph.output[:]
        del sub.graph.value_info[:]
    else:
        sub = onnx.utils.Extractor(inferred).extract_model(inputs, [latent])
    if latent != LATENT:
        rename_tensor(sub.graph, LATENT, "pwconvert_internal_z")  # keep the name `z` free for the latent
        sub.graph.node.append(helper.make_node("Identity", [latent], [LATENT], name="pwconvert_latent"))
    dims = [d.dim_param or d.dim_value for d in _dims(inferred, latent)]
    del sub.graph.output[:]
    sub.graph.output.append(helper.make_tensor_value_info(LATENT, onnx.TensorProto.FLOAT, ["batch", *dims[1:]] if dims else None))
    return sub


def rename_tensor(graph: onnx.GraphProto, old: str, new: str) -> None:
    """Rename tensor `old` everywhere in `graph`: nodes, initializers, inputs, outputs and value infos."""
    for node in graph.node:
        node.input[:] = [new if x == old else x for x in node.input]
        node.output[:] = [new if x == old else x for x in node.output]
    for tensor in graph.initializer:
        if tensor.name == old:
            tensor.name = new
    for info in [*graph.input, *graph.output, *graph.value_info]:
        if info.name == old:
            info.name = new


def _dims(inferred: onnx.ModelProto, name: str) -> list[onnx.TensorShapeProto.Dimension]:
    """The inferred shape of tensor `name` ([] when unknown)."""
    for vi in [*inferred.graph.value_info, *inferred.graph.input, *inferred.graph.output]:
        if vi.name == name and vi.type.tensor_type.HasField("shape"):
            return list(vi.type.tensor_type.shape.dim)
    return []
