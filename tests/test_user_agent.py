"""An agent as a paper's authors publish it, wrapped from a manifest alone: a state dict of their dueling CNN class
(constructor arguments), BatchNorm left in train mode by their code, a `(q, features)` tuple output, and cv2
preprocessing in their own Python (BGR weights on RGB frames, a crop, INTER_LINEAR resize, a reshape, /255, frames
stacked newest first)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml
from typer.testing import CliRunner

from pwconvert.agents import load_black_box
from pwconvert.cli.app import app
from pwconvert.manifest import load_manifest
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of

runner = CliRunner()

NETS = '''
import torch
from torch import nn


class DuelCNN(nn.Module):
    def __init__(self, h, w, output_size):
        super().__init__()
        torch.manual_seed(7)
        self.conv = nn.Conv2d(4, 8, 3, stride=2)
        self.bn = nn.BatchNorm2d(8)
        size = 8 * ((h - 3) // 2 + 1) * ((w - 3) // 2 + 1)
        self.fc_v = nn.Linear(size, 1)
        self.fc_a = nn.Linear(size, output_size)
        with torch.no_grad():
            self.bn.running_mean.uniform_(-0.5, 0.5)
            self.bn.running_var.uniform_(0.2, 3.0)

    def forward(self, x):
        x = torch.relu(self.bn(self.conv(x))).flatten(1)
        a = self.fc_a(x)
        return self.fc_v(x) + a - a.mean(dim=1, keepdim=True), x
'''
KWARGS = {"h": 16, "w": 20, "output_size": 5}


def their_frame(frame: np.ndarray) -> np.ndarray:
    """The authors' per-frame code: cv2 greyscale with BGR weights on an RGB frame, a crop, cv2.resize to 16 wide and
    20 high (cv2 takes (width, height)), reshaped (not transposed) to 16 x 20, / 255."""
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)[4:, :]
    return cv2.resize(grey, (16, 20), interpolation=cv2.INTER_LINEAR).reshape(16, 20) / 255.0


def their_input(stack: np.ndarray) -> np.ndarray:
    return np.stack([their_frame(frame) for frame in stack[::-1]]).astype(np.float32)  # newest first


def test_a_published_dueling_cnn_wraps_from_a_manifest_alone(tmp_path: Path) -> None:
    import importlib.util

    (tmp_path / "their_nets.py").write_text(NETS)
    spec = importlib.util.spec_from_file_location("_their_nets", tmp_path / "their_nets.py")
    nets = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(nets)
    weights = tmp_path / "duel_cnn.pt"
    torch.save(nets.DuelCNN(**KWARGS).state_dict(), weights)
    env = {
        "id": "PWConvertDots-v0",
        "stack": {"frames": 4, "order": "newest_first"},
        "preprocess": [
            {"grayscale": {"weights": [0.114, 0.587, 0.299]}},
            {"crop": {"top": 4}},
            {"resize": {"height": 20, "width": 16, "method": "bilinear"}},
            {"reshape": [16, 20]},
            {"scale": 1 / 255},
        ],
    }
    manifest = tmp_path / "manifest.yaml"
    manifest.write_text(yaml.safe_dump({
        "pwconvert": 1, "name": "theirs",
        "agent": {"factory": "their_nets:DuelCNN", "factory_kwargs": KWARGS, "output": 0, "latent": {"output": 1}, "batchnorm": "per_state"},
        "env": env,
        "data": {"episodes": 8, "seed": 0, "num_envs": 8},
        "actions": [{"name": f"move {i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random"}}]} for i in range(5)],
        "training": {"prototype_size": 8, "epochs": 4, "batch_size": 256, "seed": 0, "dagger": 0},
        "evaluation": {"episodes": 2},
    }, sort_keys=False))

    result = runner.invoke(app, ["wrap", str(weights), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    bundle = tmp_path / "out" / "theirs.pwnet"
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["model"]["input"]["dtype"] == "uint8" and meta["model"]["input"]["shape"] == ["batch", 4, 36, 36, 3]
    assert runner.invoke(app, ["validate", str(bundle), "--agent", str(weights), "--episodes", "2", "--no-progress"]).exit_code == 0
    inspected = runner.invoke(app, ["inspect", str(weights), "--manifest", str(manifest)])  # the manifest's preprocessing too
    assert inspected.exit_code == 0, inspected.output

    # The black box pwconvert wrapped, raw stacks in, is their code on the same stacks: their preprocessing, their
    # net with BatchNorm in train mode one state at a time, the q of the tuple; z is the tuple's features.
    loaded = load_manifest(manifest)
    observation, space = spaces_of(make_env(loaded.env), loaded.env)
    stacks = run_episodes(loaded.env, random_policy(space, 3), seed=5, steps=60).obs
    black_box = load_black_box(weights, loaded.agent, observation, env=loaded.env)
    theirs = nets.DuelCNN(**KWARGS)
    theirs.load_state_dict(torch.load(weights, weights_only=True))
    theirs.train()
    with torch.no_grad():
        rows = [theirs(torch.from_numpy(their_input(stack)[None])) for stack in stacks]
    q, features = np.concatenate([r[0].numpy() for r in rows]), np.concatenate([r[1].numpy() for r in rows])
    # cv2's fixed-point bilinear differs by at most one grey level on a few pixels (tests/test_preprocess.py); per-state
    # BatchNorm divides by each frame's own spread, which on these nearly flat frames magnifies such a level on a few
    # features, so those are held to a share, not to every element.
    np.testing.assert_allclose(black_box.outputs(stacks), q, rtol=2e-2, atol=2e-2)
    assert np.mean(np.isclose(black_box.latents(stacks), features, rtol=2e-2, atol=2e-2)) >= 0.99
    assert np.mean(black_box.outputs(stacks).argmax(axis=1) == q.argmax(axis=1)) >= 0.95


def test_a_stack_of_colour_frames_wraps_and_its_prototypes_are_drawn(tmp_path: Path) -> None:
    """FrameStackObservation over RGB frames, (2, 36, 36, 3): the wrap once died drawing the prototype pictures."""
    from PIL import Image

    agent = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(2 * 36 * 36 * 3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 5))
    path = tmp_path / "stacked.pt"
    torch.jit.script(agent.eval()).save(str(path))
    manifest = tmp_path / "manifest.yaml"
    manifest.write_text(yaml.safe_dump({
        "pwconvert": 1, "name": "colour",
        "agent": {"format": "torchscript"},
        "env": {"id": "PWConvertDots-v0", "wrappers": [{"name": "FrameStackObservation", "kwargs": {"stack_size": 2}}]},
        "data": {"episodes": 6, "seed": 0},
        "actions": [{"name": f"move {i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random"}}]} for i in range(5)],
        "training": {"prototype_size": 8, "epochs": 3, "batch_size": 256, "seed": 0, "dagger": 0},
        "evaluation": {"episodes": 1},
    }, sort_keys=False))
    result = runner.invoke(app, ["wrap", str(path), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    pictures = sorted((tmp_path / "out" / "colour.pwnet" / "prototypes").glob("*.png"))
    assert len(pictures) == 5 and all(Image.open(p).width >= 2 * 36 for p in pictures)  # both frames, side by side
