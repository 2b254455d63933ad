"""Inference: the bundle's ONNX graph against the black box exported alone to ONNX and against torch eager.

Latency per call at batch 1 and 1024, with the thread setting `pwconvert wrap` chose and recorded in the bundle,
and with each alternative (one thread; onnxruntime's default pool), both graphs under the same setting.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from common import EXAMPLES, per_call
from onnx import helper, numpy_helper

CASES = (("cartpole", "agent.pt"), ("lunarlander", "agent.zip"))
CNN_MANIFEST = """
pwconvert: 1
name: carracing-cnn
agent: {format: sb3}
env: {id: CarRacing-v3}
data: {steps: 300, seed: 0, num_envs: 4}
actions:
  - {name: steering, activation: tanh, prototypes: [{name: left, weight: -1.0, state: {ideal: [-1, 0, 0]}}, {name: right, weight: 1.0, state: {ideal: [1, 0, 0]}}]}
  - {name: gas, activation: relu, prototypes: [{name: straight, weight: 1.0, state: {ideal: [0, 1, 0]}}]}
  - {name: brake, activation: relu, prototypes: [{name: corner, weight: 1.0, state: {ideal: [0, 0, 1]}}]}
training: {epochs: 2, prototype_size: 50}
evaluation: {episodes: 0}
"""


def cnn_case(folder: Path) -> tuple[Path, Path]:
    """An SB3 PPO CnnPolicy on CarRacing-v3 (untrained: latency does not depend on the weights), wrapped."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    from pwconvert.pipeline.wrap import wrap

    agent = folder / "carracing_cnn.zip"
    PPO("CnnPolicy", gym.make("CarRacing-v3"), n_steps=64, batch_size=32, seed=0, verbose=0).save(agent)
    (folder / "carracing.yaml").write_text(CNN_MANIFEST)
    return agent, wrap(agent, folder / "carracing.yaml", folder).bundle


def black_box_graph(black_box, space) -> onnx.ModelProto:
    """The agent alone as an app would deploy it: encoder, its own head, then argmax or clipping to the bounds."""
    from pwconvert.pipeline.export import join

    inits = [numpy_helper.from_array(black_box.head.weight, "W"), numpy_helper.from_array(black_box.head.bias, "b")]
    nodes = [helper.make_node("Gemm", ["z", "W", "b"], ["action_values"], transB=1)]
    if space.discrete:
        nodes.append(helper.make_node("ArgMax", ["action_values"], ["action"], axis=1, keepdims=0))
        action = helper.make_tensor_value_info("action", onnx.TensorProto.INT64, ["batch"])
    else:
        inits += [numpy_helper.from_array(space.low, "low"), numpy_helper.from_array(space.high, "high")]
        nodes += [helper.make_node("Max", ["action_values", "low"], ["floor"]), helper.make_node("Min", ["floor", "high"], ["action"])]
        action = helper.make_tensor_value_info("action", onnx.TensorProto.FLOAT, ["batch", space.size])
    head = helper.make_graph(
        nodes, "black_box_head",
        [helper.make_tensor_value_info("z", onnx.TensorProto.FLOAT, ["batch", black_box.latent_size])],
        [action, helper.make_tensor_value_info("action_values", onnx.TensorProto.FLOAT, ["batch", black_box.output_size])],
        inits,
    )
    model = helper.make_model(head, opset_imports=[helper.make_opsetid("", 20)])
    model.ir_version = black_box.encoder.ir_version
    return join(black_box.encoder, model, outputs=("action", "action_values"))


def fixed_cost_us() -> float:
    """What onnxruntime costs per call for a graph that does nothing (one Identity on a (1, 4) input)."""
    from pwconvert.runtime.sessions import make_session

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "identity",
                              [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, ["b", 4])], [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, ["b", 4])])
    session = make_session(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)]).SerializeToString())
    x = {"x": np.zeros((1, 4), np.float32)}
    return 1e6 * per_call(lambda: session.run(None, x))


def node_profile(model: Path | bytes, obs: np.ndarray, runs: int = 3000) -> dict[str, object]:
    """onnxruntime's own profile of a graph on a batch-1 `obs`: nodes after graph optimisation, median kernel time each."""
    import json as _json

    import onnxruntime as ort

    from pwconvert.runtime.sessions import input_dtype

    with tempfile.TemporaryDirectory() as folder:
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = 1, 1
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(folder) / "ort")
        session = ort.InferenceSession(model if isinstance(model, bytes) else str(model), options, providers=["CPUExecutionProvider"])
        feed = {"obs": obs.astype(input_dtype(session))}
        for _ in range(runs):
            session.run(None, feed)
        events = _json.loads(Path(session.end_profiling()).read_text())
    kernels: dict[str, list[float]] = {}
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            kernels.setdefault(f"{event['args']['op_name']} {event['name'][: -len('_kernel_time')]}", []).append(event["dur"])
    return {
        "nodes_after_optimisation": len(kernels),
        "median_kernel_us": {name: float(np.median(durations)) for name, durations in kernels.items()},
        "note": "profiling adds its own timer cost to every node; use it for the shape of the cost, not its size",
    }


def measure(agent_path: Path, bundle_path: Path) -> dict:
    """Bundle against the black box alone (same session settings), at batch 1 and 1024, and a node profile of each."""
    from pwconvert.agents import load_black_box
    from pwconvert.agents.sb3 import rebuild
    from pwconvert.agents.torch_agents import load_torchscript
    from pwconvert.manifest import AgentSpec
    from pwconvert.runtime import Bundle
    from pwconvert.runtime.sessions import input_dtype, make_session

    bundle = Bundle.load(bundle_path)
    black_box = load_black_box(agent_path, AgentSpec(head=bundle.meta["source_agent"]["head"]), bundle.observation_space)
    alone_model = black_box_graph(black_box, bundle.action_space)
    if bundle.input_dtype == np.uint8:  # the same input as the bundle: the env's frames, cast inside the graph
        from pwconvert.pipeline.export import take_uint8

        alone_model = take_uint8(alone_model)
    alone = alone_model.SerializeToString()
    module = load_torchscript(agent_path) if agent_path.suffix == ".pt" else rebuild(agent_path, bundle.observation_space).actor
    discrete = bundle.action_space.discrete
    entry: dict[str, dict] = {}
    for batch in (1, 1024):
        obs = random_observations(bundle.observation_space, batch)
        row = {}
        chosen = bundle.meta["runtime"]["intra_op_num_threads"]
        row["threads_chosen_by_wrap"] = "one" if chosen == 1 else "onnxruntime's pool"
        for label, threads in (("chosen", chosen), ("one_thread", 1), ("ort_default_threads", 0)):
            ours = make_session(bundle_path / "model.onnx", {"intra_op_num_threads": threads})
            theirs = make_session(alone, {"intra_op_num_threads": threads})
            ours_feed, theirs_feed = {"obs": obs.astype(input_dtype(ours))}, {"obs": obs.astype(input_dtype(theirs))}
            row[f"bundle_onnx_{label}_us"] = 1e6 * per_call(lambda: ours.run(None, ours_feed))
            row[f"black_box_onnx_{label}_us"] = 1e6 * per_call(lambda: theirs.run(None, theirs_feed))
        row["bundle_runtime_act_us"] = 1e6 * per_call(lambda: bundle.act(obs))
        tensor = torch.from_numpy(obs.astype(np.float32))
        with torch.no_grad():
            row["black_box_torch_eager_us"] = 1e6 * per_call(lambda: module(tensor).argmax(dim=-1) if discrete else module(tensor))
        row["overhead_vs_black_box_onnx"] = row["bundle_onnx_chosen_us"] / row["black_box_onnx_chosen_us"]
        row["speedup_vs_torch_eager"] = row["black_box_torch_eager_us"] / row["bundle_onnx_chosen_us"]
        entry[f"batch_{batch}"] = row
    one = random_observations(bundle.observation_space, 1)
    entry["profile_batch_1"] = {"bundle": node_profile(bundle_path / "model.onnx", one), "black_box": node_profile(alone, one)}
    return entry


def random_observations(space, batch: int) -> np.ndarray:
    """Inputs of the right shape and kind: frames of random pixels, or standard normal features."""
    rng = np.random.default_rng(0)
    if space.dtype == "uint8":
        return rng.integers(0, 256, size=(batch, *space.shape), dtype=np.uint8)
    return rng.normal(size=(batch, *space.shape)).astype(np.float32)


def run(bundles: dict[str, Path], cnn: tuple[Path, Path] | None = None) -> dict:
    """`bundles` maps each example to its wrapped bundle; `cnn` is (agent, bundle) of a CnnPolicy agent."""
    from pwconvert.runtime import Bundle
    from pwconvert.runtime.sessions import SESSION_OPTIONS

    results = {"session_options": SESSION_OPTIONS, "fixed_cost_us": fixed_cost_us()}
    cases = [(EXAMPLES / name / agent, bundles[name]) for name, agent in CASES] + ([cnn] if cnn else [])
    for agent_path, bundle_path in cases:
        meta = Bundle.load(bundle_path).meta
        label = meta["env"]["id"] + ("" if bundle_path in bundles.values() else f" ({meta['source_agent']['details'].get('policy', '')}, untrained)")
        results[label] = measure(agent_path, bundle_path)
    return results
