from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from agents_for_tests import (
    BranchingAgent,
    MatMulHeadAgent,
    MLPAgent,
    SoftmaxAgent,
    TupleAgent,
)
from conftest import EXAMPLE_AGENT
from onnx import TensorProto, helper, numpy_helper

from pwconvert.agents import SUPPORTED, detect_format, load_black_box
from pwconvert.agents.onnx_graph import extract_encoder, final_linear, linear_layers
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec
from pwconvert.runtime.sessions import make_session
from pwconvert.spaces import ObservationSpace

OBS4 = ObservationSpace((4,), np.full(4, -np.inf, np.float32), np.full(4, np.inf, np.float32))
STATES = np.random.default_rng(0).normal(size=(64, 4)).astype(np.float32)


FACTORY = AgentSpec(factory="agents_for_tests:build_mlp_agent")


def _save_script(module: torch.nn.Module, path: Path) -> Path:
    torch.jit.script(module.eval()).save(str(path))
    return path


def _save_pickle(module: torch.nn.Module, path: Path) -> Path:
    torch.save(module.eval(), path)
    return path


def _save_state_dict(module: torch.nn.Module, path: Path) -> Path:
    torch.save(module.state_dict(), path)
    return path


def _save_onnx(module: torch.nn.Module, path: Path) -> Path:
    """An older-opset ONNX file with its own input name, as other tools write them."""
    torch.onnx.export(module.eval(), (torch.zeros(1, 4),), str(path), input_names=["state"], output_names=["logits"],
                      dynamic_axes={"state": {0: "n"}}, opset_version=13, dynamo=False)
    return path


# saver, the format detected, the manifest's agent section; sb3 zips are covered in test_sb3.py
FORMATS = {
    "torchscript": (_save_script, "torchscript", AgentSpec()),
    "pickled module": (_save_pickle, "torch", AgentSpec()),
    "state dict + factory": (_save_state_dict, "torch", FACTORY),
    "onnx": (_save_onnx, "onnx", AgentSpec()),
}


def test_every_supported_format_has_a_test() -> None:
    import test_sb3

    assert {fmt for _, fmt, _ in FORMATS.values()} | {"sb3"} == set(SUPPORTED)
    assert test_sb3.test_rebuilt_policy_reproduces_sb3_predict


@pytest.mark.parametrize("kind", sorted(FORMATS))
def test_split_reproduces_the_agent(kind: str, tmp_path: Path) -> None:
    agent = MLPAgent(seed=3)
    save, fmt, spec = FORMATS[kind]
    path = save(agent, tmp_path / "agent.bin")
    assert detect_format(path) == fmt
    bb = load_black_box(path, spec, OBS4, trust=True)
    assert bb.format == fmt and bb.head.name == "head" and bb.latent_size == 32 and bb.output_size == 2
    assert [layer.name for layer in bb.layers] == ["body.0", "body.2", "head"]
    with torch.no_grad():
        expected_z = agent.body(torch.from_numpy(STATES)).numpy()
        expected_y = agent(torch.from_numpy(STATES)).numpy()
    np.testing.assert_allclose(bb.latents(STATES), expected_z, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(bb.outputs(STATES), expected_y, rtol=1e-5, atol=1e-6)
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


def test_state_dict_needs_a_factory(tmp_path: Path) -> None:
    path = _save_state_dict(MLPAgent(), tmp_path / "weights.pt")
    with pytest.raises(AgentError, match=r"holds a state dict \(6 tensors: body.0.weight.*agent.factory"):
        load_black_box(path, AgentSpec(), OBS4)


def test_state_dict_nested_in_a_training_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.pt"
    torch.save({"epoch": 3, "state_dict": MLPAgent(seed=4).state_dict()}, path)
    assert load_black_box(path, FACTORY, OBS4).verify_split(STATES, "test states") < 1e-5


@pytest.mark.parametrize(
    "factory, message",
    [
        ("no_such_module:build", "module 'no_such_module' not found"),
        ("agents_for_tests:missing", "has no 'missing'"),
        ("agents_for_tests:broken_factory", "failed when called without arguments: no GPU found"),
        ("agents_for_tests:MatMulHeadAgent", r"does not fit the module.*Missing key\(s\) in state_dict: \"pi_weight\""),
    ],
)
def test_factory_errors(factory: str, message: str, tmp_path: Path) -> None:
    path = _save_state_dict(MLPAgent(), tmp_path / "weights.pt")
    with pytest.raises(AgentError, match=message):
        load_black_box(path, AgentSpec(factory=factory), OBS4)


def test_factory_module_beside_the_manifest(tmp_path: Path) -> None:
    (tmp_path / "my_policy.py").write_text("from agents_for_tests import MLPAgent\n\ndef build():\n    return MLPAgent()\n")
    path = _save_state_dict(MLPAgent(seed=9), tmp_path / "weights.pt")
    bb = load_black_box(path, AgentSpec(factory="my_policy:build", base_dir=tmp_path), OBS4)
    assert bb.details == {"factory": "my_policy:build"}


def test_onnx_black_box_keeps_working_on_other_batches(tmp_path: Path) -> None:
    path = _save_onnx(MatMulHeadAgent(), tmp_path / "agent.onnx")
    bb = load_black_box(path, AgentSpec(), OBS4)
    assert bb.format == "onnx" and bb.latent_size == 16
    assert bb.verify_split(STATES[:33], "test states") < 1e-5
    with pytest.raises(AgentError, match=r"takes observations of shape \(4,\); the environment's have shape \(3,\)"):
        load_black_box(path, AgentSpec(), ObservationSpace((3,), np.zeros(3, np.float32), np.ones(3, np.float32)))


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


def test_a_named_head_that_is_not_the_final_layer_is_taken(torchscript_agent: Path) -> None:
    """z = the named layer's input; what the agent computes after it is imitated (as with agent.latent)."""
    bb = load_black_box(torchscript_agent, AgentSpec(head="body.2"), OBS4)
    assert bb.head is None and bb.split.latent == "input of 'body.2'" and bb.latent_size == 32
    assert bb.verify_split(STATES, "test states") < 1e-5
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
    with pytest.raises(AgentError, match="not a checkpoint pwconvert recognises.*Expected a TorchScript module.*stable-baselines3 zip.*ONNX model"):
        detect_format(junk)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(AgentError, match="nothing \\(the file is empty\\)"):
        detect_format(empty)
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
    assert [(layer.name, layer.shape) for layer in layers] == [("enc", "3 -> 5"), ("pi", "5 -> 2")]
    head = final_linear(model)
    assert head is not None and head.name == "pi"
    np.testing.assert_array_equal(head.weight, w2.T)
    x = rng.normal(size=(7, 3)).astype(np.float32)
    z = make_session(extract_encoder(model, head.input).SerializeToString()).run(None, {"obs": x})[0]
    np.testing.assert_allclose(z, np.maximum(x @ w1 + b1, 0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z @ head.weight.T + head.bias, make_session(model.SerializeToString()).run(None, {"obs": x})[0], rtol=1e-5, atol=1e-5)


def test_the_schema_lists_exactly_the_registered_formats() -> None:
    import json

    schema = json.loads((Path(__file__).parent.parent / "schemas" / "manifest.schema.json").read_text())
    assert sorted(schema["properties"]["agent"]["properties"]["format"]["enum"]) == sorted(["auto", *SUPPORTED])


def test_a_trusted_pickle_finds_its_class_beside_the_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`torch.save(agent)` in the user's project: the class's module sits beside the checkpoint (or the manifest), not on
    the console script's sys.path, and loading must still find it, and say where it looked when it cannot."""
    import importlib
    import shutil
    import sys

    project, elsewhere = tmp_path / "project", tmp_path / "elsewhere"
    project.mkdir(), elsewhere.mkdir()
    (project / "pickled_project_agent.py").write_text(
        "from torch import nn\n\nclass ProjectAgent(nn.Module):\n"
        "    def __init__(self):\n        super().__init__()\n        self.body = nn.Sequential(nn.Linear(4, 8), nn.Tanh())\n        self.head = nn.Linear(8, 2)\n\n"
        "    def forward(self, x):\n        return self.head(self.body(x))\n"
    )
    monkeypatch.syspath_prepend(str(project))
    module = importlib.import_module("pickled_project_agent")
    torch.save(module.ProjectAgent().eval(), project / "agent.pt")
    sys.path.remove(str(project))
    del sys.modules["pickled_project_agent"]  # as in a fresh `pwconvert` process
    monkeypatch.chdir(elsewhere)

    assert load_black_box(project / "agent.pt", AgentSpec(), OBS4, trust=True).head.name == "head"
    del sys.modules["pickled_project_agent"]
    shutil.copy(project / "agent.pt", elsewhere / "agent.pt")
    with pytest.raises(AgentError, match=r"No module named 'pickled_project_agent'; looked in .*elsewhere and on PYTHONPATH"):
        load_black_box(elsewhere / "agent.pt", AgentSpec(base_dir=elsewhere), OBS4, trust=True)
    assert str(project) not in sys.path and str(elsewhere) not in sys.path
