"""Shared fixtures: the example agent and manifest, small agents in tmp_path, one wrapped example bundle."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pixel_envs
import pytest
import torch
import yaml
from agents_for_tests import MLPAgent

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
pixel_envs.register()

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "cartpole"
EXAMPLE_AGENT = EXAMPLE / "agent.pt"
EXAMPLE_MANIFEST = EXAMPLE / "manifest.yaml"
LUNARLANDER = ROOT / "examples" / "lunarlander"


def write_manifest(path: Path, **overrides: object) -> Path:
    """The example manifest with top-level keys replaced, written to `path`."""
    data = yaml.safe_load(EXAMPLE_MANIFEST.read_text())
    data.update(overrides)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def quick_manifest(path: Path, **overrides: object) -> Path:
    """A fast CartPole manifest (few episodes and epochs, no DAgger) for tests that exercise the pipeline, not its
    quality; tests of DAgger turn it on in their own `training`."""
    base = {
        "data": {"episodes": 6, "seed": 0},
        "training": {"prototype_size": 8, "epochs": 3, "batch_size": 256, "seed": 0, "dagger": 0},
        "evaluation": {"episodes": 2},
    }
    base.update(overrides)
    return write_manifest(path, **base)


@pytest.fixture(scope="session", autouse=True)
def temp_files_in_the_session_folder(tmp_path_factory: pytest.TempPathFactory):
    """Libraries that write to tempfile's folder write into this session's instead of the machine's /tmp (SB3 makes
    an empty SB3-<time> folder there on every learn() without a logger), so a test run leaves nothing behind."""
    before = tempfile.tempdir
    tempfile.tempdir = str(tmp_path_factory.mktemp("tempfile"))
    yield
    tempfile.tempdir = before


@pytest.fixture
def wide_console(monkeypatch: pytest.MonkeyPatch) -> None:
    """The CLI's console wide enough that no table cell wraps. rich fixes a console's width when it is made if COLUMNS
    and LINES are both set (pytest-xdist sets them in its workers), so COLUMNS at invoke time is not enough."""
    import pwconvert.cli.app as cli_app

    monkeypatch.setattr(cli_app.out, "_width", 400)


@pytest.fixture
def torchscript_agent(tmp_path: Path) -> Path:
    path = tmp_path / "mlp_script.pt"
    torch.jit.script(MLPAgent().eval()).save(str(path))
    return path


@pytest.fixture
def pickled_agent(tmp_path: Path) -> Path:
    path = tmp_path / "mlp_pickled.pt"
    torch.save(MLPAgent().eval(), path)
    return path


@pytest.fixture(scope="session")
def sb3_zoo(tmp_path_factory: pytest.TempPathFactory):
    """`sb3_zoo(name)`: a small SB3 agent of tests/sb3_zoo.py, trained once per session."""
    import sb3_zoo as zoo

    folder = tmp_path_factory.mktemp("sb3")
    trained: dict[str, zoo.Zoo] = {}

    def get(name: str) -> zoo.Zoo:
        if name not in trained:
            trained[name] = zoo.train(name, folder)
        return trained[name]

    return get


@pytest.fixture(scope="session")
def example_wrap(tmp_path_factory: pytest.TempPathFactory):
    """The README's main job: the example agent wrapped with its own manifest, unchanged (library call)."""
    from pwconvert.pipeline.wrap import wrap

    out = tmp_path_factory.mktemp("example")
    return wrap(EXAMPLE_AGENT, EXAMPLE_MANIFEST, out)


@pytest.fixture(scope="session")
def lunarlander_wrap(tmp_path_factory: pytest.TempPathFactory):
    """The stable-baselines3 LunarLander example wrapped with its own manifest."""
    from pwconvert.pipeline.wrap import wrap

    return wrap(LUNARLANDER / "agent.zip", LUNARLANDER / "manifest.yaml", tmp_path_factory.mktemp("lunarlander"))


@pytest.fixture
def bundle_copy(example_wrap, tmp_path: Path) -> Path:
    """A private copy of the example bundle, for tests that modify it."""
    target = tmp_path / example_wrap.bundle.name
    shutil.copytree(example_wrap.bundle, target)
    return target


def pytest_sessionfinish(session: pytest.Session) -> None:
    """An xdist worker hands its reliability counts to the controller, which prints the summary."""
    import tally

    if hasattr(session.config, "workeroutput"):
        session.config.workeroutput["tally"] = tally.counts()


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error) -> None:
    import tally

    if "tally" in getattr(node, "workeroutput", {}):
        tally.merge(node.workeroutput["tally"])


def pytest_terminal_summary(terminalreporter) -> None:
    """What the reliability tests tried (malformed manifests, corrupt checkpoints, tamperings, interruptions)."""
    import tally

    lines = tally.summary_lines()
    if lines:
        terminalreporter.section("reliability: attempts")
        for line in lines:
            terminalreporter.write_line(line)
