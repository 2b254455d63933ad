"""`pwconvert init --propose K`: pinned candidate prototypes per action and the sheet to choose them from."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from conftest import EXAMPLE_AGENT
from PIL import Image
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.manifest import load_manifest
from pwconvert.pipeline import scores
from pwconvert.pipeline.select import state_sha256

runner = CliRunner()


def test_propose_writes_pinned_distinct_candidates_and_their_sheet(tmp_path: Path) -> None:
    from pwconvert.agents import load_black_box
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.pipeline.sources import collect_black_box

    path = tmp_path / "m.yaml"
    made = runner.invoke(app, ["init", str(EXAMPLE_AGENT), "--env", "CartPole-v1", "--propose", "2", "-o", str(path)])
    assert made.exit_code == 0, made.output
    sheet = Image.open(tmp_path / "m.candidates.png")
    assert sheet.width >= 2 * 240 and sheet.height >= 2 * 200  # two actions by two candidates
    text = path.read_text()
    listed = re.findall(r"#\d state: \{index: (\d+)\}, sha256: ([0-9a-f]{64})", text)
    assert len(listed) == 4
    manifest = load_manifest(path)
    pinned = [(p.state.index, p.sha256) for a in manifest.actions for p in a.prototypes]
    assert pinned == [(int(listed[0][0]), listed[0][1]), (int(listed[2][0]), listed[2][1])]  # candidate #1 of each

    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(EXAMPLE_AGENT, manifest.agent, observation)
    data = collect_black_box(black_box, manifest, black_box.action_map(space), show_progress=False)  # what wrap collects
    rows = [int(row) for row, _ in listed]
    assert [state_sha256(data.obs[row]) for row in rows] == [sha for _, sha in listed]
    assert [int(data.actions[row]) for row in rows] == [0, 0, 1, 1]
    far = scores.DISTINCT_SHARE * scores.typical_distance(data.obs, np.arange(len(data)))
    states = data.obs[rows]
    assert min(np.linalg.norm(states[i] - states[j]) for i in range(4) for j in range(i)) >= far  # all four differ
    for i in range(4):
        for j in range(i):
            assert data.episode[rows[i]] != data.episode[rows[j]] or abs(int(data.step[rows[i]]) - int(data.step[rows[j]])) >= scores.MIN_STEP_GAP


def test_an_sb3_dqn_gets_several_prototypes_per_action(sb3_zoo, tmp_path: Path) -> None:
    from pwconvert.manifest.starter import VALUE_BASED_PROTOTYPES

    zoo = sb3_zoo("dqn")
    made = runner.invoke(app, ["init", str(zoo.path), "--env", zoo.env_id, "-o", str(tmp_path / "m.yaml")])
    assert made.exit_code == 0, made.output
    manifest = load_manifest(tmp_path / "m.yaml")
    assert manifest.agent.q_values is None  # known from the zip, not written
    for action in manifest.actions:
        assert [p.state.selector for p in action.prototypes] == ["confident"] * VALUE_BASED_PROTOTYPES


def test_an_action_the_black_box_rarely_takes_gets_no_more_prototypes_than_states_that_show_it(tmp_path: Path, monkeypatch) -> None:
    """Four prototypes per action (a value-based agent), but one action is chosen in two free states only and
    another never: init --propose writes two and one prototypes for them, not look-alikes of states it never chose."""
    import pwconvert.manifest.propose as propose_module
    from pwconvert.manifest.propose import Candidate, Proposal
    from pwconvert.manifest.starter import _proposed

    def candidate(action: int, row: int, shown: bool) -> Candidate:
        return Candidate(action, row, 0, row, 0.9, 1.0, f"{row:064x}", action if shown else 0, shown)

    per = [[candidate(0, 10 * k, True) for k in range(4)],
           [candidate(1, 100 + k, k < 2) for k in range(4)],
           [candidate(2, 200 + k, False) for k in range(4)]]
    monkeypatch.setattr(propose_module, "propose", lambda manifest, black_box, count: Proposal(None, per))
    monkeypatch.setattr(propose_module, "candidate_sheet", lambda manifest, proposal: Image.new("RGB", (1, 1)))
    entries = [{"name": f"a{i}", "prototypes": [{"name": f"a{i} {k}", "weight": 1.0, "state": {"select": "confident"}} for k in range(4)]}
               for i in range(3)]
    header = _proposed(None, None, 4, tmp_path / "sheet.png", entries)
    assert [[p["state"] for p in e["prototypes"]] for e in entries] == [
        [{"index": 0}, {"index": 10}, {"index": 20}, {"index": 30}], [{"index": 100}, {"index": 101}], [{"index": 200}]]
    assert "(written with 2 prototypes: only 2 of its candidates show the black box choosing it)" in header
    assert "(written with 1 prototype: the black box never chose it)" in header
    assert header.count("written with") == 2 and header.count("state: {index:") == 12  # every candidate still listed to swap in
