from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from agents_for_tests import BranchingAgent, MatMulHeadAgent, MLPAgent, SoftmaxAgent, TupleAgent
from conftest import EXAMPLE_AGENT
from pwconvert.agents import SUPPORTED, detect_format, load_black_box
from pwconvert.agents.onnx_graph import extract_encoder, final_linear, linear_layers
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec
from pwconvert.runtime import make_session
from pwconvert.spaces import ObservationSpace

OBS4 = ObservationSpace((4,), np.full(4, -np.inf, np.float32), np.full(4, np.inf, np.float32))
STATES = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)


def _save_script(module: torch.nn.Module, path: Path) -> Path:
    torch.jit.script(module.eval()).save(str(path))
    return path


def _save_pickle(module: torch.nn.Module, path: Path) -> Path:
    torch.save(module.eval(), path)
    return path


FORMATS = {"torchscript": _save_script, "torch": _save_pickle}


def test_every_supported_format_has_a_test() -> None:
    assert set(FORMATS) == set(SUPPORTED)


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_split_reproduces_the_agent(fmt: str, tmp_path: Path) -> None:
    agent = MLPAgent(seed=3)
    path = FORMATS[fmt](agent, tmp_path / "agent.pt")
    assert detect_format(path) == fmt
    bb = load_black_box(path, AgentSpec(), OBS4, trust=True)
    assert bb.format == fmt and bb.head.name == "head" and bb.latent_size == 32 and bb.output_size == 2
    assert [layer.name for layer in bb.layers] == ["body.0", "body.2", "head"]
    with torch.no_grad():
        expected_z = agent.body(torch.from_numpy(STATES)).numpy()
        expected_y = agent(torch.from_numpy(STATES)).numpy()
    np.testing.assert_allclose(bb.latents(STATES), expected_z, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(bb.head_outputs(bb.latents(STATES)), expected_y, rtol=1e-5, atol=1e-6)
    assert bb.verify_split(STATES, "test states") < 1e-5


def test_example_agent_splits_at_its_head() -> None:
    bb = load_black_box(EXAMPLE_AGENT, AgentSpec(head="head"), OBS4)
    assert bb.format == "torchscript" and bb.latent_size == 64
    assert bb.verify_split(STATES, "CartPole-v1") < 1e-5


def test_pickled_module_is_refused_without_trust(pickled_agent: Path) -> None:
    with pytest.raises(AgentError, match=r"runs arbitrary Python code.*--trust-checkpoint.*TorchScript"):
        load_black_box(pickled_agent, AgentSpec(), OBS4, trust=False)


def test_pickled_module_loads_with_trust(pickled_agent: Path) -> None:
    assert load_black_box(pickled_agent, AgentSpec(), OBS4, trust=True).head.name == "head"


def test_state_dict_explains_what_is_missing(tmp_path: Path) -> None:
    path = tmp_path / "weights.pt"
    torch.save(MLPAgent().state_dict(), path)
    with pytest.raises(AgentError, match=r"holds a state dict \(6 tensors: body.0.weight"):
        load_black_box(path, AgentSpec(), OBS4)


def test_output_after_the_head_is_rejected_with_candidates(tmp_path: Path) -> None:
    path = _save_script(SoftmaxAgent(), tmp_path / "softmax.pt")
    with pytest.raises(AgentError) as info:
        load_black_box(path, AgentSpec(), OBS4)
    message = str(info.value)
    assert "produced by a Softmax operation" in message
    assert "'body.0' (4 -> 32), 'body.2' (32 -> 32), 'head' (32 -> 2)" in message


def test_tuple_output_is_rejected(tmp_path: Path) -> None:
    path = _save_pickle(TupleAgent(), tmp_path / "tuple.pt")
    with pytest.raises(AgentError, match="returns a tuple"):
        load_black_box(path, AgentSpec(), OBS4, trust=True)


def test_named_head_must_be_the_final_layer(torchscript_agent: Path) -> None:
    with pytest.raises(AgentError, match=r"agent.head is 'body.2', which is a linear layer but not the final one.*Set agent.head to 'head'"):
        load_black_box(torchscript_agent, AgentSpec(head="body.2"), OBS4)
    with pytest.raises(AgentError, match=r"'pi', which is not a linear layer of this agent"):
        load_black_box(torchscript_agent, AgentSpec(head="pi"), OBS4)


def test_split_check_catches_a_graph_that_differs_on_real_states(tmp_path: Path) -> None:
    path = _save_pickle(BranchingAgent(), tmp_path / "branching.pt")
    bb = load_black_box(path, AgentSpec(), OBS4, trust=True)  # traced on zeros: the "else" branch only
    positive = np.abs(STATES)
    with pytest.raises(AgentError, match=r"does not reproduce the agent's output on 64 real states.*Linear layers found"):
        bb.verify_split(positive, "test states")


def test_matmul_plus_add_head_is_found(tmp_path: Path) -> None:
    path = _save_pickle(MatMulHeadAgent(), tmp_path / "matmul.pt")
    bb = load_black_box(path, AgentSpec(), OBS4, trust=True)
    assert bb.latent_size == 16
    assert bb.verify_split(STATES, "test states") < 1e-5


def test_wrong_observation_shape_is_explained(torchscript_agent: Path) -> None:
    obs3 = ObservationSpace((3,), np.full(3, -1, np.float32), np.full(3, 1, np.float32))
    with pytest.raises(AgentError, match=r"observations of shape \(2, 3\).*first linear layer 'body.0' takes 4 features"):
        load_black_box(torchscript_agent, AgentSpec(), obs3)


def test_format_mismatch_and_unknown_files(tmp_path: Path, torchscript_agent: Path) -> None:
    with pytest.raises(AgentError, match="agent.format is 'torch' but the file's content is a torchscript checkpoint"):
        load_black_box(torchscript_agent, AgentSpec(format="torch"), OBS4)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"hello, not a model")
    with pytest.raises(AgentError, match="not a checkpoint pwconvert recognises"):
        detect_format(junk)
    archive = tmp_path / "other.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("notes.txt", "x")
    with pytest.raises(AgentError, match="zip archive, but not one pwconvert knows"):
        detect_format(archive)
    with pytest.raises(AgentError, match="checkpoint not found"):
        detect_format(tmp_path / "missing.pt")


def test_truncated_torchscript_is_reported(tmp_path: Path, torchscript_agent: Path) -> None:
    broken = tmp_path / "broken.pt"
    data = torchscript_agent.read_bytes()
    broken.write_bytes(data[: len(data) // 2])
    with pytest.raises(AgentError):
        load_black_box(broken, AgentSpec(), OBS4)


def _graph(nodes, inits, out_dim: int) -> onnx.ModelProto:
    graph = helper.make_graph(
        nodes, "g",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 3])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", out_dim])],
        [numpy_helper.from_array(v, k) for k, v in inits.items()],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])


def test_linear_layers_in_hand_built_graphs() -> None:
    rng = np.random.default_rng(0)
    w1, b1 = rng.normal(size=(3, 5)).astype(np.float32), rng.normal(size=5).astype(np.float32)  # MatMul layout (in, out)
    w2, b2 = rng.normal(size=(5, 2)).astype(np.float32), rng.normal(size=2).astype(np.float32)  # Gemm with transB=0
    model = _graph(
        [
            helper.make_node("MatMul", ["obs", "enc.weight"], ["m"]),
            helper.make_node("Add", ["m", "enc.bias"], ["h"]),
            helper.make_node("Relu", ["h"], ["z"]),
            helper.make_node("Gemm", ["z", "pi.weight", "pi.bias"], ["y"], transB=0),
        ],
        {"enc.weight": w1, "enc.bias": b1, "pi.weight": w2, "pi.bias": b2},
        2,
    )
    layers = linear_layers(model)
    assert [(l.name, l.shape) for l in layers] == [("enc", "3 -> 5"), ("pi", "5 -> 2")]
    head = final_linear(model)
    assert head is not None and head.name == "pi"
    np.testing.assert_array_equal(head.weight, w2.T)
    x = rng.normal(size=(7, 3)).astype(np.float32)
    z = make_session(extract_encoder(model, head.input).SerializeToString()).run(None, {"obs": x})[0]
    np.testing.assert_allclose(z, np.maximum(x @ w1 + b1, 0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z @ head.weight.T + head.bias, make_session(model.SerializeToString()).run(None, {"obs": x})[0], rtol=1e-5, atol=1e-5)
