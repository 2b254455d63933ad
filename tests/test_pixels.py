"""Pixel agents end to end: uint8 frames into the graph, declared wrappers, frames kept on disk, not in memory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from conftest import quick_manifest
from sb3_zoo import WRAPPERS
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.collect import ON_DISK_ELEMENTS, Rows, random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of

runner = CliRunner()
STACKED = EnvSpec("PWConvertDots-v0", wrappers=WRAPPERS["ppo-stacked"])


def test_declared_wrappers_shape_the_observations() -> None:
    observation, _ = spaces_of(make_env(STACKED), STACKED)
    assert observation.shape == (4, 36, 36) and observation.dtype == "uint8"


def test_large_observations_are_kept_on_disk_in_their_own_dtype() -> None:
    _, space = spaces_of(make_env(STACKED), STACKED)
    data = run_episodes(STACKED, random_policy(space, 0), seed=0, episodes=3, num_envs=2)
    assert 4 * 36 * 36 >= ON_DISK_ELEMENTS and isinstance(data.obs, Rows)
    assert data.obs.dtype == np.uint8 and data.obs.shape == (len(data), 4, 36, 36)
    first = data.obs[0]
    env = make_env(STACKED)
    reset, _ = env.reset(seed=0)
    np.testing.assert_array_equal(first, reset)  # row 0 is episode 0's reset, whatever the write order was
    picked = data.obs[np.array([5, 1, 3])]
    assert picked.shape == (3, 4, 36, 36) and isinstance(picked, np.ndarray)
    small = run_episodes(EnvSpec("CartPole-v1"), random_policy(spaces_of(make_env(EnvSpec("CartPole-v1")), EnvSpec("CartPole-v1"))[1], 0), seed=0, episodes=2)
    assert isinstance(small.obs, np.ndarray)


def test_a_pixel_bundle_takes_uint8_frames_and_records_its_wrappers(sb3_zoo, tmp_path: Path) -> None:
    zoo = sb3_zoo("ppo-stacked")
    wrappers = [{"name": n, "kwargs": k} for n, k in WRAPPERS["ppo-stacked"]]
    actions = [{"name": f"move {i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random"}}]} for i in range(5)]
    manifest = quick_manifest(tmp_path / "m.yaml", name="dots", env={"id": "PWConvertDots-v0", "wrappers": wrappers},
                              agent={"format": "sb3", "head": None}, actions=actions)
    result = runner.invoke(app, ["wrap", str(zoo.path), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    bundle = tmp_path / "out" / "dots.pwnet"
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["env"]["wrappers"] == [{"name": "GrayscaleObservation", "kwargs": {}}, {"name": "FrameStackObservation", "kwargs": {"stack_size": 4}}]
    contract = meta["model"]["input"]
    assert (contract["dtype"], contract["shape"], contract["range"]) == ("uint8", ["batch", 4, 36, 36], {"low": 0, "high": 255, "enforced": True})
    assert "HWC->CHW" not in meta["source_agent"]["details"]["preprocessing"] and "/255" in meta["source_agent"]["details"]["preprocessing"]
    # onnxruntime alone, on what the wrapped environment returns
    session = ort.InferenceSession(str(bundle / "model.onnx"))
    assert session.get_inputs()[0].type == "tensor(uint8)"
    env = make_env(EnvSpec.from_json(meta["env"]))
    obs, _ = env.reset(seed=1)
    action, values, sims, *_ = session.run(None, {"obs": obs[None]})
    assert action.shape == (1,) and 0 <= int(action[0]) < 5 and sims.shape == (1, 5)
    assert runner.invoke(app, ["validate", str(bundle)]).exit_code == 0
    prototype = next((bundle / "prototypes").glob("*.png"))
    from PIL import Image

    assert Image.open(prototype).width >= 144  # the rendered scene (4x upscaled) beside the agent's own view
    # `explain` on a raw frame as the environment gives it (uint8), and a clear refusal of a scaled float frame
    frame, picture = tmp_path / "frame.npy", tmp_path / "why.png"
    np.save(frame, obs)
    explained = runner.invoke(app, ["explain", str(bundle), str(frame), "-o", str(picture)])
    assert explained.exit_code == 0, explained.output
    assert Image.open(picture).width > 0 and f"action: move {int(action[0])}" in explained.output
    np.save(frame, obs.astype(np.float32) / 255)
    refused = runner.invoke(app, ["explain", str(bundle), str(frame), "-o", str(tmp_path / "no.png")])
    assert refused.exit_code == 2 and "uint8 frames" in refused.output and not (tmp_path / "no.png").exists()


@pytest.mark.parametrize("name", ["ppo-cnn", "sac-cnn"])
def test_channels_last_frames_are_transposed_inside_the_graph(name: str, sb3_zoo, tmp_path: Path) -> None:
    """SB3 trains on channel-first frames; the bundle takes the env's (H, W, C) uint8 frames as they come."""
    zoo = sb3_zoo(name)
    spec = EnvSpec(zoo.env_id)
    _, space = spaces_of(make_env(spec), spec)
    if space.discrete:
        actions = [{"name": f"move {i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random"}}]} for i in range(space.size)]
    else:
        actions = [{"name": f"d{i}", "activation": "tanh", "prototypes": [{"name": f"hi{i}", "weight": 1.0, "state": {"ideal": [1.0 if j == i else 0.0 for j in range(space.size)]}},
                                                                          {"name": f"lo{i}", "weight": -1.0, "state": {"ideal": [-1.0 if j == i else 0.0 for j in range(space.size)]}}]}
                   for i in range(space.size)]
    manifest = quick_manifest(tmp_path / "m.yaml", name="dots", env={"id": zoo.env_id}, agent={"format": "sb3", "head": None}, actions=actions)
    result = runner.invoke(app, ["wrap", str(zoo.path), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    session = ort.InferenceSession(str(tmp_path / "out" / "dots.pwnet" / "model.onnx"))
    assert session.get_inputs()[0].type == "tensor(uint8)" and session.get_inputs()[0].shape[1:] == [36, 36, 3]
