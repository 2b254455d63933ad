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
from pwconvert.errors import ExportError
from pwconvert.model import ExportedPolicy
from pwconvert.runtime import OUTPUTS, make_session
from pwconvert.torch_onnx import export_module

EXPORT_RTOL = 1e-5
EXPORT_ATOL = 1e-5
TIE_MARGIN = 1e-4
"""Discrete actions are compared only where the best action leads the next by more than this."""


def _prefix_internal(model: onnx.ModelProto, prefix: str, keep: set[str]) -> onnx.ModelProto:
    """Copy of `model` with every node and internal tensor renamed `prefix + name`, except those in `keep`."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    names = {o for node in graph.node for o in node.output} | {t.name for t in graph.initializer}
    rename = {name: prefix + name for name in names if name not in keep and name}
    for node in graph.node:
        node.name = prefix + node.name
        node.input[:] = [rename.get(x, x) for x in node.input]
        node.output[:] = [rename.get(x, x) for x in node.output]
    for tensor in graph.initializer:
        tensor.name = rename.get(tensor.name, tensor.name)
    for info in graph.value_info:
        info.name = rename.get(info.name, info.name)
    return out


def join(encoder: onnx.ModelProto, wrapper: onnx.ModelProto) -> onnx.ModelProto:
    """obs -> encoder -> z -> wrapper -> (action, action_values, similarities), as one graph."""
    left = _prefix_internal(encoder, "encoder/", {"obs", LATENT})
    right = _prefix_internal(wrapper, "pwnet/", {LATENT, *OUTPUTS})
    return onnx.compose.merge_models(left, right, io_map=[(LATENT, LATENT)], producer_name="pwconvert", producer_version=__version__)


def export_policy(black_box: BlackBox, policy: ExportedPolicy, metadata: dict[str, Any]) -> onnx.ModelProto:
    """The bundle's model.onnx, metadata included, passing onnx.checker's full check."""
    example = torch.zeros((2, black_box.latent_size), dtype=torch.float32)
    try:
        wrapper = export_module(policy.eval(), example, LATENT, OUTPUTS)
    except RuntimeError as exc:
        raise ExportError(f"exporting the trained wrapper to ONNX failed: {exc}") from None
    model = join(black_box.encoder, wrapper)
    model.doc_string = "Prototype-Wrapper Network made by pwconvert: actions explained by similarity to human-chosen prototype states."
    model.graph.name = "pwnet"
    base = {"pwconvert_bundle": str(BUNDLE_FORMAT_VERSION), "pwconvert_version": __version__}
    for key, value in {**base, **metadata}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"the exported graph fails onnx.checker: {exc}") from None
    return model


@dataclass(frozen=True)
class ExportCheck:
    max_abs_diff: dict[str, float]
    tolerance_used: float
    """max |onnx - torch| / (atol + rtol * |torch|) over the compared outputs: below 1 passes."""
    action_mismatches: int
    states: int


def check_export(model: onnx.ModelProto, black_box: BlackBox, policy: ExportedPolicy, obs: np.ndarray) -> ExportCheck:
    """ONNX Runtime against the torch wrapper on held-out states; raise ExportError beyond the tolerance."""
    session = make_session(model.SerializeToString())
    got = dict(zip(OUTPUTS, session.run(list(OUTPUTS), {"obs": obs})))
    z = black_box.latents(obs)  # same batch as above, so both sides see identical latents
    with torch.no_grad():
        expected = dict(zip(OUTPUTS, (t.numpy() for t in policy(torch.as_tensor(z)))))
    diffs, problems, used = {}, [], 0.0
    for name in ("action_values", "similarities"):
        gap = np.abs(got[name] - expected[name])
        diffs[name] = float(gap.max())
        used = max(used, float(np.max(gap / (EXPORT_ATOL + EXPORT_RTOL * np.abs(expected[name])))))
        if not np.allclose(got[name], expected[name], rtol=EXPORT_RTOL, atol=EXPORT_ATOL):
            problems.append(f"{name} differ by up to {diffs[name]:.3g}")
    if policy.discrete:
        top2 = np.sort(expected["action_values"], axis=1)[:, -2:] if expected["action_values"].shape[1] > 1 else None
        decided = np.ones(len(obs), bool) if top2 is None else (top2[:, 1] - top2[:, 0]) > TIE_MARGIN
        mismatches = int(np.sum((got["action"] != expected["action"]) & decided))
    else:
        diffs["action"] = float(np.max(np.abs(got["action"] - expected["action"])))
        mismatches = int(np.sum(~np.all(np.isclose(got["action"], expected["action"], rtol=EXPORT_RTOL, atol=EXPORT_ATOL), axis=1)))
    if mismatches:
        problems.append(f"{mismatches} actions differ")
    if problems:
        raise ExportError(
            f"the ONNX graph does not reproduce the torch wrapper on {len(obs)} held-out states: {'; '.join(problems)} "
            f"(tolerance rtol {EXPORT_RTOL:g}, atol {EXPORT_ATOL:g}). No bundle was written. Please report this with the agent."
        )
    return ExportCheck(diffs, used, mismatches, len(obs))
