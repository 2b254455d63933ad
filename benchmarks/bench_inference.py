"""Inference: the bundle's ONNX graph against the black box exported alone to ONNX and against torch eager.

Latency per call at batch 1 and 1024, with the session settings pwconvert records in bundles
(pwconvert.runtime.SESSION_OPTIONS) and, to justify them, with onnxruntime's default thread pool.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import helper, numpy_helper

from common import EXAMPLES, per_call

CASES = (("cartpole", "agent.pt"), ("lunarlander", "agent.zip"))


def black_box_graph(black_box) -> onnx.ModelProto:
    """The agent alone as an app would deploy it: encoder, its own head, argmax (discrete examples)."""
    from pwconvert.export import join

    head = helper.make_graph(
        [
            helper.make_node("Gemm", ["z", "W", "b"], ["action_values"], transB=1),
            helper.make_node("ArgMax", ["action_values"], ["action"], axis=1, keepdims=0),
        ],
        "black_box_head",
        [helper.make_tensor_value_info("z", onnx.TensorProto.FLOAT, ["batch", black_box.latent_size])],
        [helper.make_tensor_value_info("action", onnx.TensorProto.INT64, ["batch"]), helper.make_tensor_value_info("action_values", onnx.TensorProto.FLOAT, ["batch", black_box.output_size])],
        [numpy_helper.from_array(black_box.head.weight, "W"), numpy_helper.from_array(black_box.head.bias, "b")],
    )
    model = helper.make_model(head, opset_imports=[helper.make_opsetid("", 20)])
    model.ir_version = black_box.encoder.ir_version
    return join(black_box.encoder, model, outputs=("action", "action_values"))


def run(bundles: dict[str, Path]) -> dict:
    from pwconvert.agents import load_black_box
    from pwconvert.agents.sb3 import rebuild
    from pwconvert.agents.torch_agents import load_torchscript
    from pwconvert.manifest import load_manifest
    from pwconvert.runtime import SESSION_OPTIONS, Bundle, make_session

    results = {"session_options": SESSION_OPTIONS}
    for name, agent in CASES:
        manifest = load_manifest(EXAMPLES / name / "manifest.yaml")
        bundle = Bundle.load(bundles[name])
        black_box = load_black_box(EXAMPLES / name / agent, manifest.agent, bundle.observation_space)
        alone = black_box_graph(black_box).SerializeToString()
        module = load_torchscript(EXAMPLES / name / agent) if agent.endswith(".pt") else rebuild(EXAMPLES / name / agent).actor
        entry: dict[str, dict] = {}
        for batch in (1, 1024):
            obs = np.random.default_rng(0).normal(size=(batch, *bundle.observation_space.shape)).astype(np.float32)
            feed = {"obs": obs}
            row = {}
            for label, threads in (("chosen", SESSION_OPTIONS["intra_op_num_threads"]), ("ort_default_threads", 0)):
                ours = make_session(bundles[name] / "model.onnx", {"intra_op_num_threads": threads})
                theirs = make_session(alone, {"intra_op_num_threads": threads})
                row[f"bundle_onnx_{label}_us"] = 1e6 * per_call(lambda: ours.run(None, feed))
                row[f"black_box_onnx_{label}_us"] = 1e6 * per_call(lambda: theirs.run(None, feed))
            row["bundle_runtime_act_us"] = 1e6 * per_call(lambda: bundle.act(obs))
            tensor = torch.from_numpy(obs)
            with torch.no_grad():
                row["black_box_torch_eager_us"] = 1e6 * per_call(lambda: module(tensor).argmax(dim=-1))
            row["overhead_vs_black_box_onnx"] = row["bundle_onnx_chosen_us"] / row["black_box_onnx_chosen_us"]
            row["speedup_vs_torch_eager"] = row["black_box_torch_eager_us"] / row["bundle_onnx_chosen_us"]
            entry[f"batch_{batch}"] = row
        results[manifest.env.id] = entry
    return results
