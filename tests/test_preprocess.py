"""Declared preprocessing (env.preprocess, env.stack) inside the bundle's graph, against cv2 and numpy on real frames.

Frames are ALE Pong frames (210 x 160 x 3 uint8). Tolerances, as measured (opencv 4.x/5.x, onnxruntime 1.2x):
- grayscale, crop, reshape, transpose, scale, resize nearest: exact (max |difference| 0).
- resize bilinear and area on uint8 frames: cv2 computes in fixed point (11-bit weights, intermediate truncation),
  the graph in float then rounds; at most 1 grey level differs, on well under 1% of pixels (measured: 0.1-0.2%
  for bilinear, < 0.1% for area; 0 for area at 210x160 -> 105x80 and 80x64, and for bilinear at 105x80).
- resize on float frames (after `scale: 1`, values 0..255): max |difference| 1.6e-3 for bilinear (cv2 sums in
  another order), 3.1e-5 for area, 0 for nearest; asserted < 2e-3.
- the PW-Net Pong pipeline (uint8 grey, crop, bilinear, reshape, / 255, newest first): max 1/255.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from conftest import quick_manifest
from torch import nn
from typer.testing import CliRunner

from pwconvert.agents import load_black_box
from pwconvert.agents.preprocess import view_function
from pwconvert.cli.app import app
from pwconvert.errors import AgentError, ManifestError
from pwconvert.explain.views import agent_input
from pwconvert.manifest import AgentSpec, EnvSpec, load_manifest
from pwconvert.manifest.preprocess import StackSpec, parse_steps, plan
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.spaces import ObservationSpace

pytest.importorskip("ale_py")

runner = CliRunner()
PONG = "ALE/Pong-v5"
BGR2GRAY_ON_RGB = [0.114, 0.587, 0.299]
PONG_STEPS = [
    {"grayscale": {"weights": BGR2GRAY_ON_RGB}},
    {"crop": {"top": 20}},
    {"resize": {"height": 80, "width": 64, "method": "bilinear"}},
    {"reshape": [64, 80]},
    {"scale": 1 / 255},
]
PONG_ENV = {"id": PONG, "kwargs": {"max_episode_steps": 40}, "stack": {"frames": 4, "order": "newest_first"}, "preprocess": PONG_STEPS}


def pong_frame(frame: np.ndarray) -> np.ndarray:
    """The PW-Net authors' Pong preprocessing, as users reproduce it (cv2's BGR weights on RGB frames)."""
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)[20:, :]
    small = cv2.resize(grey, (64, 80), interpolation=cv2.INTER_LINEAR)  # cv2 takes (width, height): 80 x 64
    return small.reshape(64, 80) / 255.0  # reshaped, not transposed


def pong_reference(stack: np.ndarray) -> np.ndarray:
    """A stack of raw frames (oldest first, as FrameStackObservation gives it) as the agent was trained on it."""
    return np.stack([pong_frame(frame) for frame in stack[::-1]]).astype(np.float32)


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    """12 Pong frames from a random-action game (every 5th step, so the ball and paddles move)."""
    env = make_env(EnvSpec(PONG))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    seen = [obs]
    for _ in range(60):
        obs, *_ = env.step(int(rng.integers(6)))
        seen.append(obs)
    env.close()
    return np.stack(seen[::5][:12])


@pytest.fixture(scope="module")
def stacks() -> np.ndarray:
    """Raw observations of the Pong env with env.stack: (N, 4, 210, 160, 3) uint8, oldest frame first."""
    spec = EnvSpec.from_json(PONG_ENV)
    env = make_env(spec)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(1)
    seen = [obs]
    for _ in range(30):
        obs, *_ = env.step(int(rng.integers(6)))
        seen.append(obs)
    env.close()
    return np.stack(seen[::3])


def run_steps(steps: list[dict], frames: np.ndarray) -> np.ndarray:
    raw = frames.shape[1:]
    space = ObservationSpace(raw, np.zeros(raw, np.float32), np.full(raw, 255, np.float32), frames.dtype.name)
    found = plan(parse_steps(steps), None, space)
    return view_function(found)(frames)


def differences(got: np.ndarray, expected: np.ndarray) -> tuple[float, float]:
    """(max |difference|, share of values that differ by more than float32 rounding of values up to 255)."""
    diff = np.abs(got.astype(np.float64) - expected.astype(np.float64))
    return float(diff.max()), float(np.mean(diff > 1e-5))


@pytest.mark.parametrize(("weights", "code"), [(BGR2GRAY_ON_RGB, cv2.COLOR_BGR2GRAY), ([0.299, 0.587, 0.114], cv2.COLOR_RGB2GRAY)])
def test_grayscale_matches_cv2(frames: np.ndarray, weights: list[float], code: int) -> None:
    got = run_steps([{"grayscale": {"weights": weights}}], frames)
    expected = np.stack([cv2.cvtColor(f, code) for f in frames])
    assert got.shape == expected.shape == (12, 210, 160)
    assert differences(got, expected)[0] == 0


def test_crop_reshape_transpose_and_scale_match_numpy(frames: np.ndarray) -> None:
    got = run_steps([{"crop": {"top": 20, "bottom": 4, "left": 3, "right": 5}}], frames)
    np.testing.assert_array_equal(got, frames[:, 20:-4, 3:-5])
    got = run_steps([{"transpose": [2, 0, 1]}, {"reshape": [-1, 160]}, {"scale": 0.5}], frames)
    expected = np.stack([f.transpose(2, 0, 1).reshape(-1, 160) * np.float32(0.5) for f in frames])
    assert got.shape == (12, 630, 160)
    np.testing.assert_array_equal(got, expected)


RESIZES = [(80, 64), (84, 84), (105, 80), (64, 80), (250, 200)]


@pytest.mark.parametrize("method", ["bilinear", "area", "nearest"])
def test_resize_matches_cv2_on_uint8_frames(frames: np.ndarray, method: str) -> None:
    flag = {"bilinear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA, "nearest": cv2.INTER_NEAREST}[method]
    for height, width in RESIZES if method != "area" else RESIZES[:-1]:
        got = run_steps([{"resize": {"height": height, "width": width, "method": method}}], frames)
        expected = np.stack([cv2.resize(f, (width, height), interpolation=flag) for f in frames])
        assert got.shape == expected.shape == (12, height, width, 3)
        worst, share = differences(got, expected)
        if method == "nearest":
            assert worst == 0, (height, width)
        else:  # cv2's fixed-point uint8 arithmetic: at most one grey level, rarely
            assert worst <= 1 and share < 0.005, (height, width, worst, share)
    grey = run_steps([{"grayscale": {"weights": BGR2GRAY_ON_RGB}}, {"resize": {"height": 80, "width": 64, "method": method}}], frames)
    expected = np.stack([cv2.resize(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY), (64, 80), interpolation=flag) for f in frames])
    assert grey.shape == (12, 80, 64) and differences(grey, expected)[0] <= 1


@pytest.mark.parametrize("method", ["bilinear", "area", "nearest"])
def test_resize_matches_cv2_on_float_frames(frames: np.ndarray, method: str) -> None:
    flag = {"bilinear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA, "nearest": cv2.INTER_NEAREST}[method]
    for height, width in RESIZES if method != "area" else RESIZES[:-1]:
        got = run_steps([{"scale": 1}, {"resize": {"height": height, "width": width, "method": method}}], frames)
        expected = np.stack([cv2.resize(f.astype(np.float32), (width, height), interpolation=flag) for f in frames])
        assert differences(got, expected)[0] < 2e-3, (height, width)  # of 255: float32 arithmetic in another order


def test_the_pong_pipeline_inside_the_graph_is_the_reference(stacks: np.ndarray) -> None:
    spec = EnvSpec.from_json(PONG_ENV)
    observation, _ = spaces_of(make_env(spec), spec)
    assert observation.shape == (4, 210, 160, 3) and observation.dtype == "uint8"  # the bundle takes env.step's output
    found = plan(spec.preprocess, spec.stack, observation)
    assert found.view.shape == (4, 64, 80) and found.view.dtype == "float32"
    got = view_function(found)(stacks)
    expected = np.stack([pong_reference(s) for s in stacks])
    worst, share = differences(got, expected)
    assert worst <= 1 / 255 + 1e-6 and share < 0.005, (worst, share)
    # the stack really is newest first: the agent's frame 0 is the latest raw frame
    np.testing.assert_allclose(got[:, 0], np.stack([pong_frame(s[-1]) for s in stacks]), atol=1 / 255 + 1e-6)
    # and FrameStackObservation is what a deque of the last 4 frames gives
    env, queue = make_env(EnvSpec(PONG)), deque(maxlen=4)
    first, _ = env.reset(seed=3)
    queue.extend([first] * 4)
    np.testing.assert_array_equal(np.stack(queue), stacks[0])


class PongNet(nn.Module):
    """A small dueling-free CNN that takes the preprocessed 4 x 64 x 80 frames."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(4, 8, 8, stride=4), nn.ReLU(), nn.Conv2d(8, 16, 4, stride=2), nn.ReLU(), nn.Flatten(),
            nn.Linear(16 * 6 * 8, 32), nn.ReLU(),
        )
        self.head = nn.Linear(32, 6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))  # takes 4 x 80 x 64 as well: only the declared order makes it right


def pong_net() -> PongNet:
    torch.manual_seed(0)
    return PongNet().eval()


FACTORY = '''
import sys
sys.path.insert(0, {tests!r})
from test_preprocess import pong_net
'''


def agent_files(folder: Path) -> dict[str, tuple[Path, AgentSpec]]:
    """The same net as TorchScript, a state dict with a factory, and ONNX (input 4 x 64 x 80 float32)."""
    net = pong_net()
    script = folder / "pong_script.pt"
    torch.jit.script(net).save(str(script))
    state = folder / "pong_state.pt"
    torch.save(net.state_dict(), state)
    (folder / "pong_factory.py").write_text(FACTORY.format(tests=str(Path(__file__).parent)))
    onnx_path = folder / "pong.onnx"
    torch.onnx.export(net, (torch.zeros(1, 4, 64, 80),), str(onnx_path), input_names=["frames"], output_names=["q"],
                      dynamic_axes={"frames": {0: "b"}, "q": {0: "b"}}, opset_version=17, dynamo=False)
    return {
        "torchscript": (script, AgentSpec()),
        "torch": (state, AgentSpec(factory="pong_factory:pong_net", base_dir=folder)),
        "onnx": (onnx_path, AgentSpec()),
    }


def test_every_format_takes_raw_frames_and_gives_the_agents_output(stacks: np.ndarray, tmp_path: Path) -> None:
    spec = EnvSpec.from_json(PONG_ENV)
    observation, _ = spaces_of(make_env(spec), spec)
    net = pong_net()
    with torch.no_grad():
        expected = net(torch.from_numpy(np.stack([pong_reference(s) for s in stacks]))).numpy()
    for fmt, (path, agent) in agent_files(tmp_path).items():
        black_box = load_black_box(path, agent, observation, env=spec)
        assert black_box.format == fmt
        got = black_box.outputs(stacks)  # raw uint8 stacks in, through the composed graph
        np.testing.assert_allclose(got, expected, atol=2e-3, err_msg=fmt)  # frames differ from cv2 by <= 1/255 rarely
        assert black_box.verify_split(stacks, PONG) < 1e-4
        assert "the agent sees (4, 64, 80) float32" in black_box.details["env_preprocess"]
        assert black_box.encoder.graph.input[0].type.tensor_type.shape.dim[1].dim_value == 4
    # without the declared preprocessing the agent refuses the raw frames: nothing passes silently
    with pytest.raises(AgentError, match="fails on a batch of observations of shape"):
        load_black_box(tmp_path / "pong_script.pt", AgentSpec(), observation)


def test_an_sb3_agent_takes_its_view_and_scales_it_itself(stacks: np.ndarray, tmp_path: Path) -> None:
    """An SB3 CnnPolicy trained on (4, 64, 80) uint8 frames: the view stays uint8 (no scale step), SB3's / 255 follows."""
    import gymnasium as gym
    from stable_baselines3 import DQN

    class Frames(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (4, 64, 80), np.uint8)
        action_space = gym.spaces.Discrete(6)

    model = DQN("CnnPolicy", Frames(), buffer_size=10, learning_starts=0, seed=0, device="cpu")
    model.save(tmp_path / "dqn.zip")
    env = dict(PONG_ENV, preprocess=PONG_STEPS[:-1])
    spec = EnvSpec.from_json(env)
    observation, _ = spaces_of(make_env(spec), spec)
    black_box = load_black_box(tmp_path / "dqn.zip", AgentSpec(), observation, env=spec)
    view = np.stack([pong_reference(s) for s in stacks]) * 255
    with torch.no_grad():
        expected = model.q_net(torch.as_tensor(np.round(view))).numpy()
    np.testing.assert_allclose(black_box.outputs(stacks), expected, atol=2e-3)
    assert black_box.verify_split(stacks, PONG) < 1e-4


def bad(steps: list[dict] | None = None, stack: dict | None = None, shape: tuple[int, ...] = (210, 160, 3)) -> str:
    space = ObservationSpace(shape, np.zeros(shape, np.float32), np.full(shape, 255, np.float32), "uint8")
    with pytest.raises(ManifestError) as caught:
        plan(parse_steps(steps or []), StackSpec.from_json(stack), space)
    return str(caught.value)


def test_steps_that_do_not_fit_the_frame_are_refused_naming_the_field() -> None:
    assert "env.preprocess[1] (crop): removes 200 + 20 of 210 rows" in bad([{"scale": 1}, {"crop": {"top": 200, "bottom": 20}}])
    assert "env.preprocess[3] (reshape): [80, 80] cannot hold frames of shape (80, 64) (5120 values" in bad(PONG_STEPS[:3] + [{"reshape": [80, 80]}])
    assert "env.preprocess[1] (grayscale): needs colour frames" in bad([{"grayscale": {"weights": BGR2GRAY_ON_RGB}}] * 2)
    assert "env.preprocess[0] (grayscale): weights must be 3 numbers" in bad([{"grayscale": {"weights": [1, 0]}}])
    assert "env.preprocess[0] (transpose): [0, 1] is not an order of the axes 0..2" in bad([{"transpose": [0, 1]}])
    assert "method area matches cv2's INTER_AREA when shrinking only" in bad([{"resize": {"height": 300, "width": 10, "method": "area"}}])
    assert "env.preprocess[0] (resize): height and width must be between 1 and 4096" in bad([{"resize": {"height": 0, "width": 10}}])
    assert "env.stack: 4 frames are declared" in bad(stack={"frames": 4, "order": "newest_first"})


def test_the_manifest_schema_checks_the_steps(tmp_path: Path) -> None:
    def refused(env: dict) -> str:
        path = quick_manifest(tmp_path / "m.yaml", env=env)
        with pytest.raises(ManifestError) as caught:
            load_manifest(path)
        return str(caught.value)

    assert "env.preprocess[0].grayscale.weights: [0.3, 0.6] is too short" in refused({"id": PONG, "preprocess": [{"grayscale": {"weights": [0.3, 0.6]}}]})
    assert "env.preprocess[0].resize.height: 0 is less than the minimum of 1" in refused({"id": PONG, "preprocess": [{"resize": {"height": 0, "width": 64}}]})
    assert "env.preprocess[0]" in refused({"id": PONG, "preprocess": [{"crop": {"top": 2}, "scale": 2}]})
    assert "env.preprocess[0]" in refused({"id": PONG, "preprocess": [{"blur": 2}]})
    assert "env.stack" in refused({"id": PONG, "stack": {"frames": 4}}) and "order" in refused({"id": PONG, "stack": {"frames": 4}})
    manifest = load_manifest(quick_manifest(tmp_path / "ok.yaml", env=PONG_ENV))
    assert manifest.env.stack == StackSpec(4, "newest_first") and [k for k, _ in manifest.env.preprocess] == ["grayscale", "crop", "resize", "reshape", "scale"]
    assert EnvSpec.from_json(manifest.env.to_json()) == manifest.env


def test_a_cnn_agent_wraps_from_a_manifest_with_declared_preprocessing(stacks: np.ndarray, tmp_path: Path) -> None:
    import onnxruntime as ort

    agent = tmp_path / "pong.pt"
    torch.jit.script(pong_net()).save(str(agent))
    actions = [{"name": f"action {i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random"}}]} for i in range(6)]
    manifest = quick_manifest(
        tmp_path / "pong.yaml", name="pong", env=PONG_ENV, agent={"format": "torchscript", "head": None}, actions=actions,
        data={"episodes": 4, "seed": 0, "num_envs": 4}, training={"prototype_size": 8, "epochs": 2, "batch_size": 256, "seed": 0, "dagger": 0},
        evaluation={"episodes": 1},
    )
    result = runner.invoke(app, ["wrap", str(agent), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    bundle = tmp_path / "out" / "pong.pwnet"
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["env"]["stack"] == {"frames": 4, "order": "newest_first", "padding": "reset"}
    assert meta["env"]["preprocess"] == yaml.safe_load(yaml.safe_dump(PONG_STEPS))
    assert (meta["model"]["input"]["dtype"], meta["model"]["input"]["shape"]) == ("uint8", ["batch", 4, 210, 160, 3])
    assert "the agent sees (4, 64, 80) float32" in meta["source_agent"]["details"]["env_preprocess"]
    session = ort.InferenceSession(str(bundle / "model.onnx"))
    action, _, sims, *_ = session.run(None, {"obs": stacks[:3]})  # raw stacks of frames, as env.step returns them
    assert action.shape == (3,) and sims.shape == (3, 6)
    assert runner.invoke(app, ["validate", str(bundle)]).exit_code == 0
    # validate and evaluate reload the agent from the bundle's record, preprocessing included
    checked = runner.invoke(app, ["validate", str(bundle), "--agent", str(agent), "--episodes", "1", "--no-progress"])
    assert checked.exit_code == 0, checked.output
    scored = runner.invoke(app, ["evaluate", str(bundle), "--agent", str(agent), "--episodes", "1", "--json", "--no-record", "--no-progress"])
    assert scored.exit_code == 0, scored.output
    state = np.load(bundle / "prototypes" / "00-p0.npy")  # a prototype is a raw observation; its picture shows the agent's view
    assert state.shape == (4, 210, 160, 3) and state.dtype == np.uint8
    np.testing.assert_allclose(agent_input(EnvSpec.from_json(meta["env"]), state), pong_reference(state), atol=1 / 255 + 1e-6)
    # a step that does not fit the environment's frames stops the wrap with exit code 2, naming the field
    wrong = quick_manifest(tmp_path / "bad.yaml", name="bad", env=dict(PONG_ENV, preprocess=PONG_STEPS[:3] + [{"reshape": [80, 80]}]),
                           agent={"format": "torchscript", "head": None}, actions=actions)
    refused = runner.invoke(app, ["wrap", str(agent), str(wrong), "-o", str(tmp_path / "out2"), "--no-progress"])
    assert refused.exit_code == 2 and "env.preprocess[3] (reshape): [80, 80] cannot hold" in refused.output, refused.output
    assert "bad.yaml" in refused.output and "(4, 210, 160, 3)" in refused.output


def test_the_schema_lists_exactly_the_steps_pwconvert_builds() -> None:
    from pwconvert.manifest.preprocess import ORDERS, PADDINGS, RESIZE_METHODS, STEPS

    schema = json.loads((Path(__file__).parent.parent / "schemas" / "manifest.schema.json").read_text())
    step = schema["$defs"]["preprocess_step"]["properties"]
    stack = schema["properties"]["env"]["properties"]["stack"]["properties"]
    assert sorted(step) == sorted(STEPS) and sorted(step["resize"]["properties"]["method"]["enum"]) == sorted(RESIZE_METHODS)
    assert sorted(stack["order"]["enum"]) == sorted(ORDERS) and sorted(stack["padding"]["enum"]) == sorted(PADDINGS)
