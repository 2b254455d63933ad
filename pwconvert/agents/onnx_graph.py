"""Split an agent's ONNX graph into an encoder (obs -> z) and the rest, which turns z into the agent's output.

Every checkpoint format is first turned into one ONNX graph (obs -> output). By default the split is at the final
linear layer, `pi(s) = W f_enc(s) + b`: this module finds the linear layers (Gemm, or MatMul with a constant weight
and an optional Add of a constant bias) and checks that the graph's output is produced by one of them. With
`agent.latent` the split is at any module's (or, in an ONNX agent, any tensor's) output, and whatever the agent
computes after it (a dueling combination, several branches, quantiles) stays the agent's own.
"""

from __future__ import annotations

import ast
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


@dataclass(frozen=True)
class LatentCandidate:
    """A module (or tensor) whose single output could be the latent z."""

    name: str
    tensor: str
    shape: tuple[int | str, ...]
    """Per state, without the batch axis; a multi-axis output is flattened into z."""

    def describe(self) -> str:
        return f"'{self.name}' ({' x '.join(map(str, self.shape)) or 'scalar'})"


NAME_SCOPES = "pkg.torch.onnx.name_scopes"
"""Where torch's dynamo exporter records a node's module scopes: "['', 'features', 'features.0', 'linear']"."""


def module_of(node: onnx.NodeProto) -> str:
    """The module path a node came from ('' for the top-level module's own ops).

    The TorchScript exporter names a scripted module's nodes by child names (`/features/0/Gemm`) and a traced one's
    by full paths (`/features/features.0/Gemm`); both give `features.0`. The dynamo exporter names nodes by op
    (`node_linear`) and keeps the module scopes, ending with the op's own name, in the node's metadata.
    """
    for prop in node.metadata_props:
        if prop.key == NAME_SCOPES:
            try:
                scopes = ast.literal_eval(prop.value)
            except (ValueError, SyntaxError):
                break
            if isinstance(scopes, list) and all(isinstance(scope, str) for scope in scopes):
                return scopes[-2] if len(scopes) >= 3 else ""
    if not node.name.startswith("/"):
        return ""
    path = ""
    for part in node.name.split("/")[1:-1]:
        path = part if not path or part.startswith(path + ".") else f"{path}.{part}"
    return path


def _consumers(model: onnx.ModelProto) -> dict[str, list[onnx.NodeProto]]:
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    return consumers


def latent_candidates(model: onnx.ModelProto) -> list[LatentCandidate]:
    """Every module of the agent with exactly one output tensor, in graph order (module paths from node names)."""
    inferred = onnx.shape_inference.infer_shapes(model)
    consumers = _consumers(model)
    graph_outputs = {o.name for o in model.graph.output}
    paths = {node.name: module_of(node) for node in model.graph.node}
    inside = lambda module, node: paths[node.name] == module or paths[node.name].startswith(module + ".")  # noqa: E731
    leaving: dict[str, list[str]] = {}
    for node in model.graph.node:
        path = paths[node.name]
        prefixes = [".".join(path.split(".")[: k + 1]) for k in range(len(path.split(".")))] if path else []
        for module in prefixes:
            for tensor in node.output:
                outside = any(not inside(module, user) for user in consumers.get(tensor, []))
                if (outside or tensor in graph_outputs) and tensor not in leaving.setdefault(module, []):
                    leaving[module].append(tensor)
    found = []
    for module, tensors in leaving.items():
        if len(tensors) == 1:
            dims = _dims(inferred, tensors[0])
            found.append(LatentCandidate(module, tensors[0], tuple(d.dim_param or d.dim_value for d in dims[1:])))
    return found


def suggest_latent(model: onnx.ModelProto, candidates: list[LatentCandidate], layers: list[LinearLayer]) -> LatentCandidate | None:
    """The candidate nearest the output that a linear layer reads and every path to the output passes through.

    That layer's output holds everything the agent decides from (a dueling net's shared features, what a softmax
    policy's logits are computed from); the shortest module name wins among those giving the same tensor.
    """
    read_by_linear = {layer.input for layer in layers}
    producers = {o: n for n in model.graph.node for o in n.output}
    output = model.graph.output[0].name
    order = {o: k for k, n in enumerate(model.graph.node) for o in n.output}

    def dominates(tensor: str) -> bool:
        seen, stack = set(), [output]
        while stack:
            name = stack.pop()
            if name == tensor or name in seen:
                continue
            seen.add(name)
            node = producers.get(name)
            if node is None:
                if any(name == i.name for i in model.graph.input):
                    return False  # reached the observation without passing `tensor`
                continue
            stack.extend(node.input)
        return True

    usable = [c for c in candidates if c.tensor in read_by_linear and c.tensor in order and dominates(c.tensor)]
    return max(usable, key=lambda c: (order[c.tensor], -len(c.name)), default=None)


def find_latent(model: onnx.ModelProto, name: str, candidates: list[LatentCandidate]) -> str | None:
    """The tensor `agent.latent` names: a module's single output (one of `candidates`), or (ONNX agents) a tensor or
    node name."""
    for candidate in candidates:
        if candidate.name == name:
            return candidate.tensor
    for node in model.graph.node:
        if name in node.output:
            return name
        if node.name == name and len(node.output) == 1:
            return node.output[0]
    return None


def expose_latent(model: onnx.ModelProto, latent: str, output: str) -> onnx.ModelProto:
    """The whole agent with two outputs: `z` (tensor `latent`, flattened per state) and `output` (its own output)."""
    graph = onnx.ModelProto()
    graph.CopyFrom(model)
    del graph.graph.value_info[:]
    original = graph.graph.output[0].name
    if LATENT in {t for node in graph.graph.node for t in node.output} | {i.name for i in graph.graph.input}:
        rename_tensor(graph.graph, LATENT, "pwconvert_internal_z")  # keep the name `z` free for the latent
        latent, original = (("pwconvert_internal_z" if name == LATENT else name) for name in (latent, original))
    graph.graph.node.append(helper.make_node("Flatten", [latent], [LATENT], name="pwconvert_latent", axis=1))
    graph.graph.node.append(helper.make_node("Identity", [original], [output], name="pwconvert_output"))
    del graph.graph.output[:]
    graph.graph.output.extend([helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None) for name in (LATENT, output)])
    return graph


def extract_encoder(model: onnx.ModelProto, latent: str) -> onnx.ModelProto:
    """The subgraph from the observation input to `latent`, with its single output renamed `z` (flattened per state)."""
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
    dims = [d.dim_param or d.dim_value for d in _dims(inferred, latent)]
    flatten = len(dims) > 2  # a convolutional latent (B, C, H, W) becomes (B, C*H*W)
    if latent != LATENT or flatten:
        rename_tensor(sub.graph, LATENT, "pwconvert_internal_z")  # keep the name `z` free for the latent
        latent = "pwconvert_internal_z" if latent == LATENT else latent
        op, attrs = ("Flatten", {"axis": 1}) if flatten else ("Identity", {})
        sub.graph.node.append(helper.make_node(op, [latent], [LATENT], name="pwconvert_latent", **attrs))
    per_state = dims[1:]
    if flatten:
        per_state = [int(np.prod(per_state))] if all(isinstance(d, int) and d > 0 for d in per_state) else ["latent"]
    del sub.graph.output[:]
    sub.graph.output.append(helper.make_tensor_value_info(LATENT, onnx.TensorProto.FLOAT, ["batch", *per_state] if dims else None))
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
