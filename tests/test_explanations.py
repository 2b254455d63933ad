"""Explanations people can see: the prototype sheet, the report, local explanations, replays, init, familiarity."""

from __future__ import annotations

import math
import re
from pathlib import Path

import browser
import numpy as np
import pytest
from conftest import EXAMPLE_AGENT, LUNARLANDER
from PIL import Image
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.explain.pictures import FRAME_WIDTH
from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.collect import run_episodes
from pwconvert.runtime import Bundle

runner = CliRunner()


def test_every_bundle_holds_a_sheet_a_card_and_a_report(example_wrap) -> None:
    bundle = example_wrap.bundle
    sheet = Image.open(bundle / "sheet.png")
    assert sheet.width > 400 and sheet.height > 200
    card = (bundle / "README.md").read_text()
    assert "![prototype sheet" in card and "(sheet.png)" in card and "report.html" in card and "Unfamiliar states" in card
    report = (bundle / "report.html").read_text()
    meta = Bundle.load(bundle).meta
    assert report.count('src="data:image/png;base64,') == len(meta["prototypes"]) + 1
    assert not re.search(r"""(src|href)=["'](https?:|//)""", report)  # self-contained: nothing fetched from a network
    for proto in meta["prototypes"]:
        assert proto["name"] in report


def test_report_renders_in_a_headless_browser(example_wrap, tmp_path: Path) -> None:
    page = (example_wrap.bundle / "report.html").as_uri()
    images = len(Bundle.load(example_wrap.bundle).meta["prototypes"]) + 1
    shown = browser.dom(page, tmp_path / "profile-dom")
    assert f'data-images="{images}/{images}"' in shown, shown[:300]  # every image decoded
    picture = browser.screenshot(page, "report.png", tmp_path / "profile-shot")
    assert picture.shape == (1800, 1200) and picture.std() > 10  # a rendered page, not a blank one


def test_explain_names_the_prototype_at_its_own_state(example_wrap, tmp_path: Path) -> None:
    bundle = Bundle.load(example_wrap.bundle)
    for proto in bundle.prototypes:
        picture = tmp_path / f"{proto.index}.png"
        result = runner.invoke(app, ["explain", str(example_wrap.bundle), str(proto.state), "-o", str(picture)])
        assert result.exit_code == 0, result.output
        text = " ".join(result.output.split())
        assert f"most similar prototype: {proto.name} (similarity {math.log(1e5):.4f})" in text
        assert f"action: {proto.action_name}" in text and "decided" in text and "familiar" in text
        assert Image.open(picture).width >= 720


def test_explain_errors_are_one_paragraph(example_wrap, tmp_path: Path) -> None:
    np.save(tmp_path / "wrong.npy", np.zeros(3, np.float32))
    result = runner.invoke(app, ["explain", str(example_wrap.bundle), str(tmp_path / "wrong.npy")])
    assert result.exit_code == 2 and "has shape (3,); the bundle takes one observation of shape (4,)" in result.output
    assert runner.invoke(app, ["explain", str(example_wrap.bundle)]).exit_code == 2


def test_episode_replay_has_one_frame_per_step(lunarlander_wrap, tmp_path: Path) -> None:
    gif = tmp_path / "episode.gif"
    result = runner.invoke(app, ["explain", str(lunarlander_wrap.bundle), "--episode", "--seed", "3", "-o", str(gif)])
    assert result.exit_code == 0, result.output
    steps = int(re.search(r"(\d+) steps", result.output).group(1))
    bundle = Bundle.load(lunarlander_wrap.bundle)
    played = run_episodes(EnvSpec("LunarLander-v3"), lambda obs: (bundle.act(obs), {}), seed=3, episodes=1)
    assert steps == len(played) and played.episode_complete.all()  # the whole episode, until the lander stopped
    movie = Image.open(gif)
    assert movie.n_frames == steps and movie.info["duration"] == 20  # LunarLander renders at 50 fps
    movie.seek(steps // 2)
    assert movie.size[0] == FRAME_WIDTH


def test_unfamiliar_states_are_flagged_in_the_runtime(example_wrap) -> None:
    bundle = Bundle.load(example_wrap.bundle)
    for proto in bundle.prototypes:
        assert bundle.explain(np.load(proto.state)).unfamiliar is False
    far = np.array([4.0, 30.0, -0.4, 40.0], np.float32)  # inside the observation space, nowhere near the data
    why = bundle.explain(far)
    assert why.unfamiliar is True and why.familiarity < bundle.familiarity_threshold


def test_the_unfamiliar_rate_rises_out_of_distribution(lunarlander_wrap) -> None:
    """In distribution at most the 5% target; with wind and turbulence (env kwargs) at least twice the target and 3
    times the calm rate; states no landing ever shows (rising at 9 units/s) nearly all flagged. A detector that never
    flags fails the lower bounds, one that always flags the upper."""
    bundle = Bundle.load(lunarlander_wrap.bundle)
    target = bundle.meta["familiarity"]["target_rate"]
    calm = run_episodes(EnvSpec("LunarLander-v3"), lambda obs: (bundle.act(obs), {}), seed=7000, episodes=20)
    windy = run_episodes(EnvSpec("LunarLander-v3", {"enable_wind": True, "wind_power": 15.0, "turbulence_power": 1.5}),
                         lambda obs: (bundle.act(obs), {}), seed=8000, episodes=20)
    calm_rate, windy_rate = float(bundle.unfamiliar(calm.obs).mean()), float(bundle.unfamiliar(windy.obs).mean())
    assert 0 < calm_rate <= target  # calibrated at a quantile of held-out states: some are flagged, not more than the target
    assert windy_rate >= max(2 * target, 3 * calm_rate), (calm_rate, windy_rate)
    rising = np.array(calm.obs, np.float32)
    assert np.abs(rising[:, 3]).max() < 1.0  # vertical velocity in the data: well below 1
    rising[:, 3] = 9.0  # inside the observation space (|v| <= 10), far outside anything a landing shows
    assert float(bundle.unfamiliar(rising).mean()) >= 0.9
    assert 0 < lunarlander_wrap.evaluation["unfamiliar_rate"] <= target


# LunarLander's wrap takes most of a minute: out of the default run. `python benchmarks/bench_unseen.py` wraps
# SB3 zips from init's manifest, and bench_prototypes.py measures `confident` prototypes on LunarLander.
@pytest.mark.parametrize("example", ["cartpole", pytest.param("lunarlander", marks=pytest.mark.slow)])
def test_init_writes_a_manifest_that_wraps_unchanged(example: str, tmp_path: Path) -> None:
    agent, env_id = (EXAMPLE_AGENT, "CartPole-v1") if example == "cartpole" else (LUNARLANDER / "agent.zip", "LunarLander-v3")
    manifest = tmp_path / "manifest.yaml"
    made = runner.invoke(app, ["init", str(agent), "--env", env_id, "-o", str(manifest)])
    assert made.exit_code == 0, made.output
    text = manifest.read_text()
    assert "select: confident" in text and ("push left" in text if example == "cartpole" else "fire main engine" in text)
    from pwconvert.pipeline.wrap import wrap

    result = wrap(agent, manifest, tmp_path / "out")
    evaluation = result.evaluation
    if example == "cartpole":  # the foundation issue's bars
        assert result.fidelity["test"] >= 0.985 and evaluation["pwnet"]["mean"] >= 0.97 * evaluation["black_box"]["mean"]
    else:  # the checkpoints issue's bars
        assert evaluation["fidelity_on_visited"] >= 0.97 and evaluation["pwnet"]["mean"] >= 0.95 * evaluation["black_box"]["mean"]
    for name in ("sheet.png", "README.md", "report.html"):
        assert (result.bundle / name).is_file()


def test_init_for_continuous_actions(sb3_zoo) -> None:
    zoo = sb3_zoo("sac")
    made = runner.invoke(app, ["init", str(zoo.path), "--env", "Pendulum-v1"])
    assert made.exit_code == 0, made.output
    import yaml

    manifest = yaml.safe_load(made.output)
    (action,) = manifest["actions"]
    assert action["name"] == "torque" and action["activation"] == "tanh"
    assert [(p["weight"], p["state"]["ideal"]) for p in action["prototypes"]] == [(1.0, [2.0]), (-1.0, [-2.0])]
