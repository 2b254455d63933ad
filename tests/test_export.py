from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import helper, numpy_helper

from pwconvert.agents import load_black_box
from pwconvert.errors import ExportError
from pwconvert.manifest import AgentSpec
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.export import LatentProbe, check_export, export_policy, torch_outputs
from pwconvert.pipeline.model import APPROXIMATION_SLACK, ExportedPolicy, PWNet
from pwconvert.runtime import OUTPUTS
from pwconvert.runtime.sessions import make_session
from pwconvert.spaces import ActionSpace, ObservationSpace

OBS4 = ObservationSpace((4,), np.full(4, -np.inf, np.float32), np.full(4, np.inf, np.float32))
STATES = np.random.default_rng(1).normal(size=(200, 4)).astype(np.float32)
SPACES = {
    "discrete": (ActionSpace("discrete", 2), ()),
    "box": (ActionSpace("box", 2, low=np.array([-1, 0], np.float32), high=np.array([1, 0.5], np.float32)), ("tanh", "relu")),
}


def _policy(black_box, space: ActionSpace, activations: tuple[str, ...]) -> ExportedPolicy:
    torch.manual_seed(0)
    z = black_box.latents(STATES[:3])
    weights = torch.tensor([[1.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    net = PWNet(torch.as_tensor(z), weights, activations, 6, 1e-5)
    return ExportedPolicy(net, ActionMap(space)).eval()


@pytest.mark.parametrize("kind", sorted(SPACES))
def test_onnx_matches_torch_and_keeps_the_contract(kind: str, torchscript_agent: Path, tmp_path: Path) -> None:
    space, activations = SPACES[kind]
    black_box = load_black_box(torchscript_agent, AgentSpec(), OBS4)
    policy = _policy(black_box, space, activations)
    model = export_policy(black_box, policy, {"action_names": ["a", "b"]})
    check = check_export(LatentProbe(model), black_box, policy, STATES)
    # check_export raises beyond its tolerance; what it reports must also show that it compared every output
    assert check.states == 200 and set(check.max_abs_diff) == {"similarities", "action_values", "contributions", "familiarity", *(["action"] if kind == "box" else [])}
    assert max(check.max_abs_diff.values()) < 1e-4  # a fixed bound, independent of the tolerance's widening near prototypes

    path = tmp_path / "model.onnx"
    onnx.save_model(model, str(path), save_as_external_data=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mlp_script.pt", "model.onnx"]
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert props["pwconvert_bundle"] == "1" and json.loads(props["action_names"]) == ["a", "b"]

    session = make_session(path)
    assert [i.name for i in session.get_inputs()] == ["obs"] and [o.name for o in session.get_outputs()] == list(OUTPUTS)
    expected = torch_outputs(policy, black_box.latents(STATES))  # torch on the black box's own latents, not the graph's
    for batch in (1, 33):
        action, values, sims, contributions, familiarity = session.run(None, {"obs": STATES[:batch]})
        assert values.shape == (batch, 2) and sims.shape == contributions.shape == (batch, 3) and familiarity.shape == (batch,)
        np.testing.assert_allclose(contributions, expected["contributions"][:batch], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(familiarity, expected["familiarity"][:batch], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(sims, expected["similarities"][:batch], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(values, expected["action_values"][:batch], rtol=1e-4, atol=1e-4)
        if kind == "discrete":
            clear = np.abs(np.diff(expected["action_values"][:batch], axis=1))[:, 0] > 1e-3  # not a near tie
            assert clear.sum() >= 0.9 * batch
            np.testing.assert_array_equal(action[clear], expected["action"][:batch][clear])
        else:
            np.testing.assert_allclose(action, expected["action"][:batch], rtol=1e-4, atol=1e-4)
        assert action.shape == ((batch,) if kind == "discrete" else (batch, 2))
        assert action.dtype == (np.int64 if kind == "discrete" else np.float32)
    # the latent prototypes are constants of the graph: no input but obs
    assert len(session.get_inputs()) == 1
    # nothing of the build machine: the exporter's per-node source paths and line numbers are stripped
    import pwconvert

    assert not any(node.metadata_props for node in model.graph.node)
    assert str(Path(pwconvert.__file__).parent).encode() not in path.read_bytes()


def test_a_graph_that_differs_from_torch_is_refused(torchscript_agent: Path) -> None:
    space, activations = SPACES["discrete"]
    black_box = load_black_box(torchscript_agent, AgentSpec(), OBS4)
    policy = _policy(black_box, space, activations)
    model = export_policy(black_box, policy, {})
    target = next(t for t in model.graph.initializer if t.name.startswith("pwnet/") and numpy_helper.to_array(t).size > 10)
    values = numpy_helper.to_array(target).copy()
    values += np.random.default_rng(0).normal(0.0, 0.05, values.shape).astype(values.dtype)  # not a constant shift: layer norm would cancel that
    target.CopyFrom(numpy_helper.from_array(values, target.name))
    with pytest.raises(ExportError, match=r"does not reproduce the torch wrapper on 200 held-out states.*No bundle was written"):
        check_export(LatentProbe(model), black_box, policy, STATES)


def test_exported_continuous_actions_never_leave_the_bounds(torchscript_agent: Path) -> None:
    """W' large enough to saturate tanh and push relu past the ceiling: the graph's clip still holds every bound."""
    space, activations = SPACES["box"]
    black_box = load_black_box(torchscript_agent, AgentSpec(), OBS4)
    torch.manual_seed(0)
    net = PWNet(torch.as_tensor(black_box.latents(STATES[:3])), torch.tensor([[100.0, -100.0, 0.0], [0.0, 0.0, 100.0]]), activations, 6, 1e-5)
    model = export_policy(black_box, ExportedPolicy(net, ActionMap(space)).eval(), {})
    action, values, *_ = make_session(model.SerializeToString()).run(None, {"obs": STATES})
    assert np.abs(values).max() > 10  # saturated
    assert np.all(action >= space.low) and np.all(action <= space.high)
    assert np.isin(space.high, action).all()  # the ceiling was reached, so it was tested


@pytest.mark.parametrize(("op", "low", "high"), [("Tanh", -1.0, 1.0), ("Sigmoid", 0.0, 1.0)])
def test_onnxruntime_approximations_stay_within_the_slack_the_export_assumes(op: str, low: float, high: float) -> None:
    graph = helper.make_graph([helper.make_node(op, ["x"], ["y"])], "g", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [None])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [None])])
    session = make_session(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)]).SerializeToString())
    x = np.concatenate([np.linspace(-60, 60, 1_000_001, dtype=np.float32), np.random.default_rng(0).uniform(-20, 20, 1_000_000).astype(np.float32)])
    y = session.run(None, {"x": x})[0]
    assert low - APPROXIMATION_SLACK < y.min() and y.max() < high + APPROXIMATION_SLACK


def _graph(obs_dims: list, nodes: list, weights: dict[str, tuple[int, ...]]) -> onnx.ModelProto:
    initializers = [numpy_helper.from_array(np.ones(shape, np.float32), name) for name, shape in weights.items()]
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("obs", onnx.TensorProto.FLOAT, obs_dims)],
        [helper.make_tensor_value_info("out", onnx.TensorProto.FLOAT, None)], initializers,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_multiply_adds_are_counted_from_the_graphs_shapes() -> None:
    from pwconvert.pipeline.export import multiply_adds

    nodes = [
        helper.make_node("Conv", ["obs", "kernel"], ["maps"]),  # [1,4,6,6] outputs x 3*3*3 weights each
        helper.make_node("Flatten", ["maps"], ["flat"]),
        helper.make_node("Gemm", ["flat", "dense"], ["hidden"]),  # 5 outputs x 144 inputs
        helper.make_node("MatMul", ["hidden", "last"], ["out"]),  # 2 x 5
    ]
    model = _graph(["batch", 3, 8, 8], nodes, {"kernel": (4, 3, 3, 3), "dense": (144, 5), "last": (5, 2)})
    assert multiply_adds(model) == 144 * 27 + 5 * 144 + 2 * 5
    unknown = _graph(["batch", "width"], [helper.make_node("MatMul", ["obs", "last"], ["out"])], {"last": (5, 2)})
    assert multiply_adds(unknown) is None  # a width onnx cannot infer: no count, rather than a low one
