"""viewer.html and replay.mp4: the recorded episode every bundle carries, checked against the runtime and in a browser."""

from __future__ import annotations

import html
import json
import re
from pathlib import Path
from typing import Any

import av
import browser
import numpy as np
import pytest
import torch
from agents_for_tests import MLPAgent
from conftest import quick_manifest
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.explain.episode import Episode
from pwconvert.explain.pictures import FRAME_WIDTH
from pwconvert.manifest import EnvSpec
from pwconvert.runtime import Bundle

runner = CliRunner()


def viewer_data(bundle: Path) -> dict[str, Any]:
    """The JSON the page draws from, as embedded in viewer.html."""
    page = (bundle / "viewer.html").read_text()
    found = re.search(r'<script id="replay-data" type="application/json">(.*?)</script>', page, re.S)
    assert found is not None, "viewer.html embeds no replay data"
    return json.loads(found.group(1))


def movie_frames(path: Path) -> tuple[int, tuple[int, int], float]:
    """(frames decoded, (width, height), frame rate) of an MP4."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
        return len(frames), (stream.width, stream.height), float(stream.average_rate)


def check_replay(bundle_dir: Path) -> dict[str, Any]:
    """The recorded episode is the runtime's own: replaying its seed gives the same actions, similarities, deciding
    prototypes and flags; the viewer and the movie are hashed, self-contained and hold one frame per step."""
    bundle = Bundle.load(bundle_dir)
    meta, data = bundle.meta, viewer_data(bundle_dir)
    replay = meta["replay"]
    steps = data["steps"]
    assert replay["steps"] == len(steps) == len(data["scenes"]) and 1 <= len(steps) <= replay["max_steps"]
    assert {"viewer.html", "replay.mp4"} <= set(meta["files"])
    episode = Episode(bundle, EnvSpec.from_json(meta["env"]), replay["seed"], replay["steps"])
    played = list(episode)
    assert len(played) == len(steps) and played[-1].last == replay["ended"]
    for recorded, step in zip(steps, played):
        why = step.why
        np.testing.assert_allclose(recorded["s"], why.similarities, atol=1e-4)
        np.testing.assert_allclose(recorded["v"], why.action_values, atol=1e-4)
        np.testing.assert_allclose(recorded["a"], why.action, atol=1e-4)
        assert recorded["d"] == [p.index for p in why.deciding] and recorded["u"] == why.unfamiliar
        if step.obs.ndim == 1:  # a feature vector is shown as numbers too
            np.testing.assert_allclose(recorded["o"], step.obs, atol=1e-4)
        else:
            assert "o" not in recorded
    assert replay["return"] == pytest.approx(sum(s.reward for s in played))
    page = (bundle_dir / "viewer.html").read_text()
    assert not re.search(r"""(src|href)=["']?(https?:|//)|<link\b|url\(|@import|fetch\(|XMLHttpRequest""", page)  # nothing from a network
    assert all(s.startswith("data:image/png;base64,") for s in data["scenes"])
    assert all(p["image"].startswith("data:image/png;base64,") for p in data["prototypes"])
    frames, size, fps = movie_frames(bundle_dir / "replay.mp4")
    assert frames == len(steps) and fps == replay["fps"] and size[0] == FRAME_WIDTH and size[1] % 2 == 0
    card = (bundle_dir / "README.md").read_text()
    assert "[viewer.html](viewer.html)" in card and "[replay.mp4](replay.mp4)" in card
    return data


def check_in_browser(bundle_dir: Path, name: str, tmp_path: Path) -> None:
    """Scrub by address (#step=N): the page shows that step's action and flag, every image decodes; a screenshot."""
    bundle = Bundle.load(bundle_dir)
    data = viewer_data(bundle_dir)
    n = len(data["steps"])
    step = n * 2 // 3
    page = (bundle_dir / "viewer.html").as_uri() + f"#step={step}"
    shown = browser.dom(page, tmp_path / "profile-dom")
    assert f'data-step="{step}"' in shown
    images = 1 + len(data["steps"][step]["d"])  # the scene and the deciding prototypes' pictures
    assert f'data-images="{images}/{images}"' in shown, shown[:400]
    action = html.unescape(re.search(r'<span id="action">(.*?)</span>', shown).group(1))
    recorded = data["steps"][step]["a"]
    if bundle.action_space.discrete:
        assert action == bundle.action_names[recorded - bundle.action_space.start]
    else:
        assert action == ", ".join(f"{name} {value:.3f}" for name, value in zip(bundle.action_names, recorded))
    flag = re.search(r'<span id="flag" class="flag ([a-z]+)">', shown).group(1)
    assert flag == {True: "unfamiliar", False: "familiar", None: "none"}[data["steps"][step]["u"]]
    assert f"step {step} / {n - 1}" in shown
    if "o" in data["steps"][step]:
        assert f"<td>{html.escape(data['labels'][0] if data['labels'] else 'obs[0]')}</td><td>{data['steps'][step]['o'][0]:.3f}</td>" in shown
    beyond = browser.dom((bundle_dir / "viewer.html").as_uri() + f"#step={n + 50}", tmp_path / "profile-end")
    assert f'data-step="{n - 1}"' in beyond  # past the end: the last step, not a blank page
    picture = browser.screenshot(page, f"viewer-{name}.png", tmp_path / "profile-shot", size=(1200, 1000))
    assert picture.shape == (1000, 1200) and picture.std() > 10


def test_the_example_bundle_replays_its_episode(example_wrap, tmp_path: Path) -> None:
    data = check_replay(example_wrap.bundle)
    assert data["discrete"] and all(isinstance(s["a"], int) for s in data["steps"])
    check_in_browser(example_wrap.bundle, "cartpole", tmp_path)


def test_a_continuous_bundle_replays_its_episode(tmp_path: Path) -> None:
    """Pendulum-v1: per step an action vector in the bounds, one deciding prototype per action dimension."""
    agent = tmp_path / "pendulum.pt"
    torch.jit.script(MLPAgent(n_in=3, n_out=1, seed=2).eval()).save(str(agent))
    manifest = quick_manifest(
        tmp_path / "pendulum.yaml", name="pendulum", env={"id": "Pendulum-v1"}, agent={"format": "torchscript", "head": None},
        data={"episodes": 5, "seed": 0}, training={"prototype_size": 8, "epochs": 3, "batch_size": 64, "seed": 0},
        actions=[{"name": "torque", "prototypes": [{"name": "clockwise", "weight": 1.0, "state": {"ideal": [2.0]}},
                                                   {"name": "anticlockwise", "weight": -1.0, "state": {"ideal": [-2.0]}}]}],
    )
    made = runner.invoke(app, ["wrap", str(agent), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert made.exit_code == 0, made.output
    bundle_dir = tmp_path / "out" / "pendulum.pwnet"
    data = check_replay(bundle_dir)
    assert not data["discrete"] and all(len(s["a"]) == 1 and abs(s["a"][0]) <= 2.0 and len(s["d"]) == 1 for s in data["steps"])
    check_in_browser(bundle_dir, "pendulum", tmp_path)


def test_an_edited_viewer_is_refused(bundle_copy: Path) -> None:
    page = bundle_copy / "viewer.html"
    page.write_text(page.read_text().replace('"u":false', '"u":true', 1))
    with pytest.raises(Exception, match="viewer.html: missing or different"):
        Bundle.load(bundle_copy)


def test_explain_writes_an_mp4_replay(example_wrap, tmp_path: Path) -> None:
    movie = tmp_path / "run.mp4"
    result = runner.invoke(app, ["explain", str(example_wrap.bundle), "--episode", "--seed", "4", "--max-steps", "37", "-o", str(movie)])
    assert result.exit_code == 0, result.output
    assert "37 steps" in result.output
    frames, (width, height), fps = movie_frames(movie)
    assert frames == 37 and width == FRAME_WIDTH and height % 2 == 0 and fps == 50  # CartPole renders at 50 fps
    assert not list(tmp_path.glob(".*partial"))


def test_an_unknown_replay_suffix_is_refused_before_playing(example_wrap, tmp_path: Path) -> None:
    target = tmp_path / "run.avi"
    result = runner.invoke(app, ["explain", str(example_wrap.bundle), "--episode", "-o", str(target)])
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "run.avi" in text and ".mp4" in text and ".gif" in text and "Traceback" not in text
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_an_environment_that_cannot_render_replays_its_observations(example_wrap, tmp_path: Path) -> None:
    """No rgb_array frames: each step's scene is the agent's view of the observation (a chart of the state)."""
    import gymnasium as gym
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv
    from PIL import Image

    from pwconvert.explain.replay import record_replay
    from pwconvert.explain.viewer import render_viewer

    class Unrendered(CartPoleEnv):
        metadata = {"render_modes": [], "render_fps": 50}

    if "UnrenderedCartPole-v0" not in gym.registry:
        gym.register("UnrenderedCartPole-v0", entry_point=Unrendered, max_episode_steps=500)
    bundle = Bundle.load(example_wrap.bundle)
    recording = record_replay(bundle, EnvSpec("UnrenderedCartPole-v0"), seed=3, max_steps=20)
    assert not recording.rendered and recording.summary()["scenes"] == "observations" and recording.summary()["max_steps"] == 20
    assert len(recording.steps) == len(recording.scenes) == 20
    (tmp_path / "replay.mp4").write_bytes(recording.movie)
    assert movie_frames(tmp_path / "replay.mp4")[0] == 20
    images = {p["image"]: Image.open(example_wrap.bundle / p["image"]) for p in bundle.meta["prototypes"]}
    page = render_viewer(bundle.meta, recording, images)
    assert "the observation as the agent sees it" in page and page.count("data:image/png;base64,") == 20 + len(bundle.prototypes)
