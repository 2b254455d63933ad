"""One ONNX graph for the bundle: the black box's encoder (obs -> z) joined to the trained wrapper (z -> outputs).

The encoder subgraph is reused as loaded (whatever the checkpoint format was); the wrapper is exported from
torch with its prototypes cached as constants. Before anything is written the joined graph is run in
onnxruntime and compared with the torch wrapper.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnx
import torch

from pwconvert import BUNDLE_FORMAT_VERSION, __version__
from pwconvert.agents import BlackBox
from pwconvert.agents.onnx_graph import LATENT
from pwconvert.agents.torch_onnx import export_module
from pwconvert.errors import ExportError
from pwconvert.pipeline.model import ExportedPolicy
from pwconvert.pipeline.tolerances import compare_outputs
from pwconvert.runtime import OUTPUTS
from pwconvert.runtime.sessions import make_session, run_chunked

EXPORT_RTOL = 1e-5
EXPORT_ATOL = 1e-5


def _prefix_internal(model: onnx.ModelProto, prefix: str, keep: set[str]) -> onnx.ModelProto:
    """Copy of `model` with every node and internal tensor renamed `prefix + name`, except those in `keep`."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    names = {o for node in graph.node for o in node.output} | {t.name for t in graph.initializer}
    rename = {name: prefix + name for name in names if name not in keep and name}
    for index, node in enumerate(graph.node):
        node.name = prefix + (node.name or f"{node.op_type}_{index}")  # unnamed nodes must not collide
        node.input[:] = [rename.get(x, x) for x in node.input]
        node.output[:] = [rename.get(x, x) for x in node.output]
    for tensor in graph.initializer:
        tensor.name = rename.get(tensor.name, tensor.name)
    for info in graph.value_info:
        info.name = rename.get(info.name, info.name)
    return out


def join(encoder: onnx.ModelProto, wrapper: onnx.ModelProto, outputs: tuple[str, ...] = OUTPUTS) -> onnx.ModelProto:
    """obs -> encoder -> z -> wrapper -> `outputs` (the bundle's three by default), as one graph."""
    left = _prefix_internal(encoder, "encoder/", {"obs", LATENT})
    right = _prefix_internal(wrapper, "pwnet/", {LATENT, *outputs})
    return onnx.compose.merge_models(left, right, io_map=[(LATENT, LATENT)], producer_name="pwconvert", producer_version=__version__)


def take_uint8(model: onnx.ModelProto) -> onnx.ModelProto:
    """The graph with a uint8 `obs` input, cast to float in the graph (pixels are fed as the env gives them)."""
    from pwconvert.agents.onnx_graph import rename_tensor

    rename_tensor(model.graph, "obs", "obs_float")
    model.graph.node.insert(0, onnx.helper.make_node("Cast", ["obs"], ["obs_float"], to=onnx.TensorProto.FLOAT, name="pwconvert_obs_to_float"))
    original = model.graph.input[0]
    dims = [d.dim_param or d.dim_value for d in original.type.tensor_type.shape.dim]
    del model.graph.input[:]
    model.graph.input.append(onnx.helper.make_tensor_value_info("obs", onnx.TensorProto.UINT8, dims))
    return model


def export_policy(black_box: BlackBox, policy: ExportedPolicy, metadata: dict[str, Any], uint8_input: bool = False) -> onnx.ModelProto:
    """The bundle's model.onnx, metadata included, passing onnx.checker's full check; `uint8_input` for pixels."""
    example = torch.zeros((2, black_box.latent_size), dtype=torch.float32)
    try:
        wrapper = export_module(policy.eval(), example, LATENT, OUTPUTS)
    except RuntimeError as exc:
        raise ExportError(f"exporting the trained wrapper to ONNX failed: {exc}") from exc
    model = join(black_box.encoder, wrapper)
    if uint8_input:
        model = take_uint8(model)
    model.doc_string = "Prototype-Wrapper Network made by pwconvert: actions explained by similarity to human-chosen prototype states."
    model.graph.name = "pwnet"
    base = {"pwconvert_bundle": str(BUNDLE_FORMAT_VERSION), "pwconvert_version": __version__}
    for key, value in {**base, **metadata}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"the exported graph fails onnx.checker: {exc}") from exc
    return model


def multiply_adds(model: onnx.ModelProto) -> int | None:
    """Multiply-adds in one batch-1 call of `model` (MatMul, Gemm, Conv, ConvTranspose), from onnx's shape
    inference; None when a shape stays unknown. A deterministic measure of the work behind the thread choice."""
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    for graph_input in probe.graph.input:
        dims = graph_input.type.tensor_type.shape.dim
        if len(dims) and not dims[0].HasField("dim_value"):
            dims[0].dim_value = 1  # the batch
    del probe.graph.value_info[:]  # shapes recorded with a symbolic batch would be kept as they are
    for graph_output in probe.graph.output:
        graph_output.type.tensor_type.ClearField("shape")
    try:
        probe = onnx.shape_inference.infer_shapes(probe, data_prop=True)
    except onnx.shape_inference.InferenceError:
        return None
    shapes = {t.name: list(t.dims) for t in probe.graph.initializer}
    for info in (*probe.graph.input, *probe.graph.value_info, *probe.graph.output):
        shapes[info.name] = [d.dim_value if d.HasField("dim_value") else None for d in info.type.tensor_type.shape.dim]
    total = 0
    for node in probe.graph.node:
        if node.op_type not in ("MatMul", "Gemm", "Conv", "ConvTranspose"):
            continue
        first, weight, out = (shapes.get(name) for name in (node.input[0], node.input[1], node.output[0]))
        if any(shape is None or not shape or None in shape for shape in (first, weight, out)):
            return None
        if node.op_type == "MatMul":
            total += int(np.prod(out)) * first[-1]
        elif node.op_type == "Gemm":
            transposed = any(a.name == "transA" and a.i for a in node.attribute)
            total += int(np.prod(out)) * (first[0] if transposed else first[-1])
        elif node.op_type == "Conv":
            total += int(np.prod(out)) * int(np.prod(weight[1:]))
        else:  # ConvTranspose: every input element meets every kernel weight of its group
            total += int(np.prod(first)) * int(np.prod(weight[1:]))
    return total


@dataclass(frozen=True)
class ExportCheck:
    max_abs_diff: dict[str, float]
    tolerance_used: float
    """Largest |onnx - torch| / tolerance over the compared outputs (see pwconvert.pipeline.tolerances): below 1 passes."""
    action_mismatches: int
    states: int


class LatentProbe:
    """The bundle's graph with the latent z exposed as an extra output (for checks; never shipped).

    Comparing the graph with torch on the very latents the graph computed isolates what the export must get
    right from float32 noise in the encoder, which the similarity amplifies near a prototype (d(sim)/d(d^2) is
    -1/(d^2 + eps) there).
    """

    def __init__(self, model: onnx.ModelProto) -> None:
        probe = onnx.ModelProto()
        probe.CopyFrom(model)
        probe.graph.output.append(onnx.helper.make_tensor_value_info(LATENT, onnx.TensorProto.FLOAT, None))
        self._session = make_session(probe.SerializeToString())

    def run(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(z, the three outputs) for a batch of observations."""
        *outputs, z = run_chunked(self._session, [*OUTPUTS, LATENT], obs)
        return z, dict(zip(OUTPUTS, outputs))


def torch_outputs(policy: ExportedPolicy, z: np.ndarray) -> dict[str, np.ndarray]:
    """The trained PW-Net's outputs (its plain computation, not the export layout) on latents `z`."""
    with torch.no_grad():
        return dict(zip(OUTPUTS, (t.numpy() for t in policy.reference(torch.as_tensor(z)))))


def check_export(probe: LatentProbe, black_box: BlackBox, policy: ExportedPolicy, obs: np.ndarray) -> ExportCheck:
    """ONNX Runtime against the torch wrapper on held-out states; raise ExportError beyond the tolerance.

    The graph's encoder must give the black box's latents (up to float32 noise), and the graph's outputs must
    match the torch wrapper applied to the graph's own latents within rtol and atol 1e-5.
    """
    z, got = probe.run(obs)
    reference = black_box.latents(obs)
    z_scale = float(np.max(np.abs(reference))) or 1.0
    if not np.allclose(z, reference, rtol=1e-4, atol=1e-4 * z_scale):
        raise ExportError(f"the bundle's encoder does not reproduce the black box's latents (max |difference| {float(np.max(np.abs(z - reference))):.3g}). No bundle was written. Please report this with the agent.")
    expected = torch_outputs(policy, z)
    action_scale = None if policy.discrete else policy.scale.numpy()
    model = policy.model
    comparison = compare_outputs(got, expected, model.weights.numpy(), action_scale, model.cached_prototypes.numpy(), model.eps, EXPORT_RTOL, EXPORT_ATOL)
    if not comparison.passed:
        raise ExportError(
            f"the ONNX graph does not reproduce the torch wrapper on {len(obs)} held-out states: {'; '.join(comparison.problems)} "
            f"(tolerance rtol {EXPORT_RTOL:g}, atol {EXPORT_ATOL:g}). No bundle was written. Please report this with the agent."
        )
    return ExportCheck(comparison.max_abs_diff, comparison.tolerance_used, comparison.action_mismatches, len(obs))
