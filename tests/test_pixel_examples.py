"""The committed pixel examples (CarRacing-v3 and Atari Breakout) wrap with their own manifests, on less data.

The full wraps take minutes (CarRacing renders ~150 frames/s); their reward and fidelity are measured by the
commands in README.md and recorded in the closing notes. Here each manifest runs as committed except for the
amount of data, the epochs, DAgger's rounds (one, of one episode) and the evaluation episodes, which proves the real agent,
environment, wrappers and prototypes go through the whole pipeline, and that the bundle runs on raw observations
with onnxruntime alone.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import yaml
from conftest import ROOT
from PIL import Image
from test_viewer import check_in_browser, check_replay

from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.envs import make_env
from pwconvert.pipeline.validate import validate_bundle
from pwconvert.pipeline.wrap import wrap
from pwconvert.runtime import Bundle

EXAMPLES = ROOT / "examples"


def shortened(name: str, folder: Path, steps: int) -> Path:
    manifest = yaml.safe_load((EXAMPLES / name / "manifest.yaml").read_text())
    manifest["data"] = {"steps": steps, "seed": 0, "num_envs": 4}
    manifest["training"]["epochs"] = 2
    manifest["training"]["dagger"] = 1  # each round drives the env; one round of one episode shows they work on pixels
    manifest["training"]["dagger_episodes"] = 1
    manifest["evaluation"] = {"episodes": 0}
    path = folder / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest))
    return path


@pytest.mark.parametrize(
    ("name", "steps", "shape"),
    [
        # two minutes of rendering; out of the default run: `python benchmarks/bench_examples.py carracing` wraps and
        # validates the example in full, and `python -m pytest -m slow` runs this
        pytest.param("carracing", 400, (96, 96, 3), marks=pytest.mark.slow),
        ("breakout", 800, (4, 84, 84)),
    ],
)
def test_pixel_example_wraps_and_runs_on_raw_frames(name: str, steps: int, shape: tuple[int, ...], tmp_path: Path) -> None:
    result = wrap(EXAMPLES / name / "agent.pt", shortened(name, tmp_path, steps), tmp_path / "out")
    meta = json.loads((result.bundle / "bundle.json").read_text())
    assert (meta["model"]["input"]["dtype"], meta["model"]["input"]["shape"]) == ("uint8", ["batch", *shape])
    env = make_env(EnvSpec.from_json(meta["env"]))  # what an app rebuilds from the bundle alone
    obs, _ = env.reset(seed=5)
    assert obs.dtype == np.uint8 and obs.shape == shape
    session = ort.InferenceSession(str(result.bundle / "model.onnx"), providers=["CPUExecutionProvider"])
    action, _, similarities, *_ = session.run(None, {"obs": obs[None]})
    assert env.action_space.contains(action[0] if meta["action_space"]["type"] == "discrete" else action[0].astype(np.float32))
    assert similarities.shape == (1, len(meta["prototypes"]))
    bundle = Bundle.load(result.bundle)
    discrete = meta["action_space"]["type"] == "discrete"
    frames = [obs]
    for _ in range(7):  # a few raw frames of a running episode, driven by the bundle
        frame, *_ = env.step(bundle.act(frames[-1]))
        frames.append(frame)
    batch = np.stack(frames)
    reference = session.run(["action"], {"obs": batch})[0]  # plain onnxruntime on the same raw frames
    single = bundle.act(obs)
    if discrete:
        assert isinstance(single, int) and single == int(reference[0])
        np.testing.assert_array_equal(bundle.act(batch), reference)
    else:
        np.testing.assert_allclose(single, reference[0], rtol=0, atol=1e-5)
        np.testing.assert_allclose(bundle.act(batch), reference, rtol=0, atol=1e-5)
    assert bundle.act(batch).shape == reference.shape == (len(frames), *(() if discrete else (env.action_space.shape[0],)))
    with pytest.raises(ValueError, match="uint8 frames exactly as the environment gives them"):
        bundle.act(obs.astype(np.float32) / 255.0)  # frames scaled by the app: refused, not silently misread
    for prototype in meta["prototypes"]:
        picture = Image.open(result.bundle / prototype["image"])
        assert picture.width > 2 * shape[1]  # the rendered scene in colour beside the agent's own view
    assert validate_bundle(result.bundle).passed
    check_replay(result.bundle)  # the recorded episode: rendered frames, the runtime's numbers, an MP4 of it
    check_in_browser(result.bundle, name, tmp_path)  # viewer-NAME.png in $PWCONVERT_TEST_ARTIFACTS
