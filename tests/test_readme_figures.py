"""Every measured figure in README.md is the one its results file holds, printed the way README prints it.

The mapping below (FIGURES) is the contract: each entry is a README passage with `{...}` placeholders in Python's
format syntax, and the values that fill them, each read from a results file that a script in benchmarks/ writes
(or from the committed file or code constant the passage describes). A figure drifts from its results file, or a
cited file or key is missing, and test_readme_prints_the_figure fails naming the passage. Every percentage and
every "Nx" ratio in README must lie inside a mapped passage or an ALLOWED one (settings, targets, paper quotes);
test_every_percentage_and_ratio_is_accounted_for fails on one that is neither.

No training and no environments: this reads files only. To refresh a figure, rerun the script that writes its
file (each file's Markdown twin says how), then update README to what this test expects.

    benchmarks/results.json      python benchmarks/run.py                      (RESULTS.md)
    benchmarks/fidelity.json     python benchmarks/bench_fidelity.py           (FIDELITY.md)
    benchmarks/unseen.json       python benchmarks/bench_unseen.py             (UNSEEN.md)
    benchmarks/pixels.json       python benchmarks/bench_pixels.py out/        (PIXELS.md)
    benchmarks/unfamiliar.json   python benchmarks/bench_unfamiliar.py         (UNFAMILIAR.md)
    benchmarks/examples.json     python benchmarks/bench_examples.py NAME ...  (EXAMPLES.md)
    benchmarks/schedules.json    python benchmarks/bench_schedules.py          (SCHEDULES.md)
    benchmarks/dagger.json       python benchmarks/bench_dagger.py             (DAGGER.md)
    benchmarks/near_ties.json    python benchmarks/bench_near_ties.py          (NEAR_TIES.md)
    benchmarks/passes.json       python benchmarks/bench_passes.py             (PASSES.md)
    benchmarks/reproduce/results/*.json   python benchmarks/reproduce/reproduce.py   (reproduce/TABLES.md)
"""

from __future__ import annotations

import ast
import functools
import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

RESULTS = "benchmarks/results.json"
FIDELITY = "benchmarks/fidelity.json"
UNSEEN = "benchmarks/unseen.json"
PIXELS = "benchmarks/pixels.json"
UNFAMILIAR = "benchmarks/unfamiliar.json"
EXAMPLES = "benchmarks/examples.json"
SCHEDULES = "benchmarks/schedules.json"
DAGGER = "benchmarks/dagger.json"
NEAR_TIES = "benchmarks/near_ties.json"
PASSES = "benchmarks/passes.json"
TABLES = "benchmarks/reproduce/results/{}.json"

CARTPOLE_PPO = "cases/CartPole-v1, PPO (TorchScript)"
LUNAR_PPO = "cases/LunarLander-v3, PPO (SB3)"
LUNAR_DQN = "cases/LunarLander-v3, DQN (SB3)"
DQN_PAPER = "cases/LunarLander-v3, DQN (SB3), manifest_paper.yaml: 1 class_mean prototype per action"
"""bench_dagger's DQN cases: the paper's setup, and the example's own manifest (DQN_EXAMPLE)."""
DQN_EXAMPLE = "cases/LunarLander-v3, DQN (SB3), the example's manifest: 4 prototypes per action"
DUELING = "cases/CartPole-v1, dueling Q-net via agent.latent (TorchScript)"
CNN = "inference/CarRacing-v3 (CnnPolicy (NatureCNN), untrained)"
INIT = "wraps/init's manifest (4 prototypes per action)"
"""init's wrap of a value-based agent; ONE keeps its first prototype per action only."""
ONE = "wraps/init's first prototype per action only"
CLASS_MEAN = "wraps/1 prototype per action, select: class_mean"
DQN_INIT = f"agents/dqn/{INIT}"
A2C_INIT = "agents/a2c/wraps/init's manifest (1 prototype per action)"
QRDQN_INIT = f"agents/qrdqn/{INIT}"
DUELING_INIT = f"agents/dueling/{INIT}"
ACROBOT_DQN_INIT = f"agents/acrobot-dqn/{INIT}"
ACROBOT_PPO_INIT = "agents/acrobot-ppo/wraps/init's manifest (1 prototype per action)"
TQC_INIT = "agents/tqc/wraps/init's manifest (2 prototypes per action)"


def normalize(text: str) -> str:
    """README wraps its lines anywhere: compare with every run of whitespace as one space."""
    return " ".join(text.split())


# ----------------------------------------------------------------------------------------------- where values come from


@functools.cache
def _json(file: str) -> object:
    path = ROOT / file
    assert path.is_file(), f"{file} is missing: README cites it"
    return json.loads(path.read_text())


class Value:
    def get(self) -> object:
        raise NotImplementedError


@dataclass(frozen=True)
class J(Value):
    """A value in a JSON results file. `path` is keys joined by '/'; in a list, an index or `key=value` picks an item."""

    file: str
    path: str

    def get(self) -> object:
        node = _json(self.file)
        for key in self.path.split("/"):
            if isinstance(node, list):
                if "=" in key:
                    field, wanted = key.split("=", 1)
                    found = [item for item in node if str(item.get(field)) == wanted]
                    assert len(found) == 1, f"{self.file}: {self.path}: {len(found)} items with {key}"
                    node = found[0]
                else:
                    node = node[int(key)]
            else:
                assert isinstance(node, dict) and key in node, f"{self.file} has no {self.path!r} (no {key!r})"
                node = node[key]
        assert node is not None, f"{self.file}: {self.path} is null"
        return node


@dataclass(frozen=True)
class Code(Value):
    """A number in a committed source file: group 1 of `pattern` (a threshold or setting the README states)."""

    file: str
    pattern: str

    def get(self) -> object:
        text = (ROOT / self.file).read_text()
        found = re.findall(self.pattern, text, re.MULTILINE)
        assert len(found) == 1, f"{self.file}: {len(found)} matches for {self.pattern!r}"
        return ast.literal_eval(found[0])


def Const(file: str, name: str) -> Code:  # noqa: N802 - reads like the other sources
    """A module-level constant, `NAME = literal`."""
    return Code(file, rf"^{name}\s*=\s*([-+0-9.eE_]+)\s*(?:#.*)?$")


@dataclass(frozen=True)
class Size(Value):
    """A committed file's size in `unit` (KB or MB, decimal), to two significant figures as README gives it."""

    file: str
    unit: str

    def get(self) -> object:
        size = (ROOT / self.file).stat().st_size / {"KB": 1e3, "MB": 1e6}[self.unit]
        return float(f"{size:.2g}")


@dataclass(frozen=True)
class Calc(Value):
    """A value computed from others (a ratio, a range's end, a sum)."""

    fn: Callable[..., object]
    args: tuple[Value, ...]

    def get(self) -> object:
        return self.fn(*(a.get() for a in self.args))


def Ratio(a: Value, b: Value) -> Calc:  # noqa: N802
    return Calc(lambda x, y: x / y, (a, b))


def Min(*values: Value) -> Calc:  # noqa: N802
    return Calc(lambda *x: min(x), values)


def Max(*values: Value) -> Calc:  # noqa: N802
    return Calc(lambda *x: max(x), values)


def Minutes(seconds: Value) -> Calc:  # noqa: N802
    return Calc(lambda s: s / 60, (seconds,))


def Percent(value: Value) -> Calc:  # noqa: N802
    """For figures README prints as bare percentages (`99.80 ± 0.06`)."""
    return Calc(lambda v: 100 * v, (value,))


def Rounds(rounds: Value, places: int = 1) -> Calc:  # noqa: N802
    """A DAgger round list (bundle.json's, or a benchmark's) as README prints it, each round as DAgger compared it
    (its mean over episodes, or pooled where measured before DAgger compared by it): `50.7% -> 73.3% -> ...`."""
    return Calc(lambda rs: " -> ".join(f"{100 * r.get('per_episode', r)['value']:.{places}f}%" for r in rs), (rounds,))


def _rule(statistic: str, patience: int) -> Calc:
    """A stopping rule bench_dagger replayed on the `dqn` case's rounds."""
    def pick(rules: list[dict]) -> dict:
        found = [r for r in rules if r["statistic"] == statistic and r["patience"] == patience]
        assert len(found) == 1, f"{DAGGER}: {len(found)} replays of ({statistic}, {patience})"
        return found[0]
    return Calc(pick, (J(DAGGER, f"{DQN_EXAMPLE}/stopping_rules"),))


def below(value: Value, bound: Value) -> Calc:
    """`value`, where README says it is under `bound`; otherwise a text no placeholder prints, so the passage fails."""
    return Calc(lambda v, b: v if v < b else f"{v} (not under {b})", (value, bound))


def only_if(value: Value, condition: Value) -> Calc:
    """`value`, where README states `condition` of it; otherwise a text no placeholder prints, so the passage fails."""
    return Calc(lambda v, ok: v if ok else f"{v} (the condition README states is false)", (value, condition))


def outside_bound(wrap: str) -> Calc:
    """A wrap's 30-episode reward, where README says it is more than 5% of the black box's below it."""
    def check(ours: float, theirs: float) -> object:
        return ours if ours < theirs - 0.05 * abs(theirs) else f"{ours} (within 5% of {theirs})"
    return Calc(check, (J(UNSEEN, f"{wrap}/evaluation/pwnet/mean"), J(UNSEEN, f"{wrap}/evaluation/black_box/mean")))


def costliest(wrap: str) -> Calc:
    """The differing episode of a wrap's reward attribution where the first different action cost the black box most."""
    return Calc(lambda episodes: min(episodes, key=lambda e: e["black_box_after"] - e["black_box_return"]),
                (J(UNSEEN, f"{wrap}/reward_attribution/per_episode"),))


def least_confidence(wrap: str) -> Calc:
    """The black box's confidence percentile at a wrap's least sure prototype (bench_unseen records each one's)."""
    return Calc(lambda protos: min(p["confidence_percentile"] for p in protos), (J(UNSEEN, f"{wrap}/prototypes"),))


def speedup(case: str) -> Calc:
    """Training time of the authors' loop over pwconvert's default fit (bench_fidelity, same latents, one thread)."""
    return Ratio(J(FIDELITY, f"{case}/authors_loop/seconds"), J(FIDELITY, f"{case}/pwconvert_first_fit/seconds"))


TRAINING_CASES = (CARTPOLE_PPO, LUNAR_PPO, LUNAR_DQN, DUELING)
"""bench_fidelity's agents."""


def nearest_bound(case: str, first_seed: bool) -> Calc:
    """`case`'s training-time ratio (authors' loop over pwconvert's default fit), at the run's first seed or by the
    mean over its seeds, where README says it is the smallest of the four and every one meets the issue's 30x;
    otherwise a text no placeholder prints, so the passage fails."""
    def ratio(agent: str) -> Calc:
        if first_seed:
            return speedup(agent)
        return Ratio(J(FIDELITY, f"{agent}/seeds/authors_loop_mean/seconds"), J(FIDELITY, f"{agent}/seeds/pwconvert_first_fit_mean/seconds"))

    def check(*ratios: float) -> object:
        ours = ratios[TRAINING_CASES.index(case)]
        return ours if ours == min(ratios) and ours >= 30 else f"{ours} (not the smallest of {ratios}, or under 30x)"

    return Calc(check, tuple(ratio(agent) for agent in TRAINING_CASES))


def node_cost(env: str) -> Calc:
    """Microseconds per graph node the wrapper adds at batch 1: the latency difference over the node difference."""
    row, prof = f"inference/{env}/batch_1", f"inference/{env}/profile_batch_1"
    return Calc(lambda b, bb, n, nb: (b - bb) / (n - nb), (J(RESULTS, f"{row}/bundle_onnx_chosen_us"), J(RESULTS, f"{row}/black_box_onnx_chosen_us"),
                                                       J(RESULTS, f"{prof}/bundle/nodes_after_optimisation"), J(RESULTS, f"{prof}/black_box/nodes_after_optimisation")))


def extra_nodes(env: str) -> Calc:
    prof = f"inference/{env}/profile_batch_1"
    return Calc(lambda n, nb: n - nb, (J(RESULTS, f"{prof}/bundle/nodes_after_optimisation"), J(RESULTS, f"{prof}/black_box/nodes_after_optimisation")))


def pool_speedup(example: str) -> Calc:
    """The bundle on one thread over the bundle on onnxruntime's pool, batch 1 (bench_pixels)."""
    return Ratio(J(PIXELS, f"{example}/batch_1/one_thread/bundle_us"), J(PIXELS, f"{example}/batch_1/pool/bundle_us"))


def worst_episodes(example: str) -> tuple[Value, ...]:
    """An example's on-policy disagreements held by its worst episodes, all of them, how many episodes those are, of
    how many, and the longest one's states (pipeline.fidelity.worst_episodes, counted as the card counts them)."""
    score = f"{example}/evaluation/on_policy"
    worst = J(EXAMPLES, f"{score}/worst_episodes")
    return (Calc(lambda ws: round(sum((1 - w["value"]) * w["states"] for w in ws)), (worst,)),
            Calc(lambda v, n: round((1 - v) * n), (J(EXAMPLES, f"{score}/value"), J(EXAMPLES, f"{score}/states"))),
            Calc(len, (worst,)), J(EXAMPLES, f"{example}/evaluation/episodes"), Calc(lambda ws: max(w["states"] for w in ws), (worst,)))


# ---------------------------------------------------------------------------------------------------------- the mapping


@dataclass(frozen=True)
class Figure:
    template: str
    """README's words around the figures, `{...}` where each figure goes, formatted as README prints it."""
    values: tuple[Value, ...]

    def rendered(self) -> str:
        return normalize(self.template.format(*(v.get() for v in self.values)))

    def pattern(self) -> re.Pattern[str]:
        """The passage with any number (or `a -> b -> ...` list of them: Rounds) in each placeholder: where README
        states these figures, whatever they are."""
        parts = re.split(r"\{[^{}]*\}", normalize(self.template))
        number = r"[-+]?[0-9][0-9.,e+-]*%?"  # `{:.1%}` prints its own %
        return re.compile(f"{number}(?: -> {number})*".join(re.escape(p) for p in parts))


def F(template: str, *values: Value) -> Figure:  # noqa: N802
    return Figure(template, values)


def table_row(label: str, domain: str, fidelity_formats: tuple[str, str, str, str]) -> Figure:
    """A row of README's comparison table: the black box's reward, then reward and fidelity of each method in turn."""
    file = TABLES.format(domain)
    cells = " | ".join(f"{{:.1f}}, {fmt}" for fmt in fidelity_formats)
    values: list[Value] = [J(file, "rows/method=black-box/reward/mean")]
    for method in ("pwnet", "pwnet-star", "kmeans", "viper"):
        values += [J(file, f"rows/method={method}/reward/mean"), J(file, f"rows/method={method}/fidelity/mean")]
    return Figure(f"| {label} | {{:.1f}} | {cells} |", tuple(values))


FAMILIARITY_TARGET = Code("pwconvert/manifest/__init__.py", r"^    familiarity_target: float = ([0-9.]+)$")
"""evaluation.familiarity_target's default."""

FIGURES: list[Figure] = [
    # What `wrap` does: the CartPole example, end to end (benchmarks/run.py -> bench_wrap)
    F("On the example ({} CPU cores, benchmarks/RESULTS.md): on-policy accuracy {:.2%}, held-out {:.2%}, reward {:.0f} of {:.0f}, about {:.0f} s wall time.",
      J(RESULTS, "machine/cores"), J(RESULTS, "wrap/cartpole/evaluation/on_policy/value"), J(RESULTS, "wrap/cartpole/fidelity/test"),
      J(RESULTS, "wrap/cartpole/evaluation/pwnet/mean"), J(RESULTS, "wrap/cartpole/evaluation/black_box/mean"), J(RESULTS, "wrap/cartpole/wall_seconds")),
    # Settings the prose states, checked against the code that defines them
    F("has not improved by {:.1%} for `patience: {}` epochs", Const("pwconvert/pipeline/train.py", "IMPROVEMENT"),
      Code("pwconvert/manifest/__init__.py", r"^    patience: int = (\d+)$")),
    F("lr: {}, lr_decay: {},", Code("pwconvert/manifest/__init__.py", r"^    lr: float = ([0-9.]+)$"),
      Code("pwconvert/manifest/__init__.py", r"^    lr_decay: float = ([0-9.]+)$")),
    F("from the evaluation seed, for at most\n{} steps (`REPLAY_STEPS`", Const("pwconvert/explain/replay.py", "REPLAY_STEPS")),
    F("the black box values the bundle's action within {:.0%} of its best action's value", Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE")),
    F("accuracy may fall {} below it, judged by the fresh accuracy's 99.9% upper confidence bound", Const("pwconvert/pipeline/validate.py", "ACCURACY_DROP")),
    F("calibrated on the held-out episodes at its {:.1%} quantile so that at most {:.0%} of new in-distribution states are flagged",
      Calc(lambda share, target: share * target, (Const("pwconvert/pipeline/wrap.py", "CALIBRATION_SHARE"), FAMILIARITY_TARGET)), FAMILIARITY_TARGET),
    # Unfamiliar states (bench_unfamiliar.py)
    F("On the LunarLander example {:.1%} of {} new episodes' states are flagged; with wind and turbulence (`enable_wind: true, wind_power: {:.0f}, "
      "turbulence_power: {}`, where the agent's reward falls from {:.0f} to {:.0f}), {:.1%}; with observation noise (sigma {}), {:.1%}. "
      "On CartPole {:.1%} in distribution, {:.1%} with noise sigma {}",
      J(UNFAMILIAR, "lunarlander/conditions/in distribution/unfamiliar_rate"), J(UNFAMILIAR, "lunarlander/episodes"),
      J(UNFAMILIAR, "lunarlander/conditions/wind and turbulence/env_kwargs/wind_power"),
      J(UNFAMILIAR, "lunarlander/conditions/wind and turbulence/env_kwargs/turbulence_power"),
      J(UNFAMILIAR, "lunarlander/conditions/in distribution/black_box_reward/mean"),
      J(UNFAMILIAR, "lunarlander/conditions/wind and turbulence/black_box_reward/mean"),
      J(UNFAMILIAR, "lunarlander/conditions/wind and turbulence/unfamiliar_rate"),
      J(UNFAMILIAR, "lunarlander/conditions/observation noise/noise_sigma"), J(UNFAMILIAR, "lunarlander/conditions/observation noise/unfamiliar_rate"),
      J(UNFAMILIAR, "cartpole/conditions/in distribution/unfamiliar_rate"), J(UNFAMILIAR, "cartpole/conditions/observation noise/unfamiliar_rate"),
      J(UNFAMILIAR, "cartpole/conditions/observation noise/noise_sigma")),
    # The example agents: file sizes (the committed files), wrap results (results.json, examples.json, fidelity.json)
    F("| `examples/cartpole/` | TorchScript actor ({:.0f} KB), PPO written here |", Size("examples/cartpole/agent.pt", "KB")),
    F("30 seeded episodes) | on-policy accuracy {:.2%}, held-out {:.2%}, reward {:.0f} of {:.0f} ([benchmarks/RESULTS.md](benchmarks/RESULTS.md)) |",
      J(RESULTS, "wrap/cartpole/evaluation/on_policy/value"), J(RESULTS, "wrap/cartpole/fidelity/test"),
      J(RESULTS, "wrap/cartpole/evaluation/pwnet/mean"), J(RESULTS, "wrap/cartpole/evaluation/black_box/mean")),
    F("stable-baselines3 SAC `MlpPolicy` zip ({:.0f} KB)", Size("examples/pendulum/agent.zip", "KB")),
    F("| held-out MSE {:.2g}, reward {:.1f} against the black box's {:.1f} ({} episodes, same seeds; [benchmarks/EXAMPLES.md](benchmarks/EXAMPLES.md)) |",
      J(EXAMPLES, "pendulum/fidelity/test"), J(EXAMPLES, "pendulum/evaluation/pwnet/mean"), J(EXAMPLES, "pendulum/evaluation/black_box/mean"),
      J(EXAMPLES, "pendulum/evaluation/episodes")),
    F("stable-baselines3 PPO `MlpPolicy` zip ({:.0f} KB)", Size("examples/lunarlander/agent.zip", "KB")),
    F("| on-policy accuracy {:.2%}, held-out {:.2%}, reward {:.1f} against the black box's {:.1f} ({} episodes, same seeds; [benchmarks/RESULTS.md](benchmarks/RESULTS.md)) |",
      J(RESULTS, "wrap/lunarlander/evaluation/on_policy/value"), J(RESULTS, "wrap/lunarlander/fidelity/test"),
      J(RESULTS, "wrap/lunarlander/evaluation/pwnet/mean"), J(RESULTS, "wrap/lunarlander/evaluation/black_box/mean"),
      J(RESULTS, "wrap/lunarlander/evaluation/episodes")),
    F("stable-baselines3 DQN `MlpPolicy` zip ({:.1f} MB; 256x256 Q-network)", Size("examples/lunarlander_dqn/agent.zip", "MB")),
    F("| on-policy accuracy {:.1%}, {:.1%} within {:.0%} of the best Q-value, reward {:.1f} against the black box's {:.1f} ({} episodes, same seeds); "
      "{:.1f} min ([benchmarks/EXAMPLES.md](benchmarks/EXAMPLES.md)) |",
      J(EXAMPLES, "lunarlander_dqn/evaluation/on_policy/value"), J(EXAMPLES, "lunarlander_dqn/evaluation/on_policy/near_tie"),
      J(EXAMPLES, "lunarlander_dqn/evaluation/on_policy/near_tie_margin"), J(EXAMPLES, "lunarlander_dqn/evaluation/pwnet/mean"),
      J(EXAMPLES, "lunarlander_dqn/evaluation/black_box/mean"), J(EXAMPLES, "lunarlander_dqn/evaluation/episodes"),
      Minutes(J(EXAMPLES, "lunarlander_dqn/wall_seconds"))),
    F("On the LunarLander DQN example, {} of the {} states where the bundle disagrees with the agent fall in {} of the {} evaluation episodes, "
      "the longest of them {} steps", *worst_episodes("lunarlander_dqn")),
    F("TorchScript CNN on the raw 96x96 RGB frame ({:.1f} MB)", Size("examples/carracing/agent.pt", "MB")),
    F("the CNN alone is the black box (saved only if it scores at least {:.0%} of the driver's reward)",
      Code("examples/carracing/train_agent.py", r"np\.mean\(cnn_rewards\) < ([0-9.]+) \* np\.mean\(driver_rewards\)")),
    F("| held-out MSE {:.1e}, {:.1e} on the states the bundle visits, reward {:.1f} against the black box's {:.1f} ({} episodes, same seeds); {:.1f} min "
      "([benchmarks/EXAMPLES.md](benchmarks/EXAMPLES.md)) |",
      J(EXAMPLES, "carracing/fidelity/test"), J(EXAMPLES, "carracing/evaluation/on_policy/value"), J(EXAMPLES, "carracing/evaluation/pwnet/mean"),
      J(EXAMPLES, "carracing/evaluation/black_box/mean"), J(EXAMPLES, "carracing/evaluation/episodes"), Minutes(J(EXAMPLES, "carracing/wall_seconds"))),
    F("TorchScript CNN on 4 stacked 84x84 grey frames ({:.1f} MB;", Size("examples/breakout/agent.pt", "MB")),
    F("the CNN alone is the black box (saved only if it scores at least {} times random play)",
      Code("examples/breakout/train_agent.py", r"np\.mean\(cnn_scores\) < ([0-9]+) \* max")),
    F("| held-out accuracy {:.2%}, reward {:.1f} against the black box's {:.1f} ({} episodes, same seeds), {:.2%} agreement on the states the bundle "
      "visits; {:.1f} min ([benchmarks/EXAMPLES.md](benchmarks/EXAMPLES.md)) |",
      J(EXAMPLES, "breakout/fidelity/test"), J(EXAMPLES, "breakout/evaluation/pwnet/mean"), J(EXAMPLES, "breakout/evaluation/black_box/mean"),
      J(EXAMPLES, "breakout/evaluation/episodes"), J(EXAMPLES, "breakout/evaluation/on_policy/value"), Minutes(J(EXAMPLES, "breakout/wall_seconds"))),
    F("Peak memory of the wrap ([benchmarks/EXAMPLES.md](benchmarks/EXAMPLES.md)): {:.0f} MB for Breakout ({} games), {:.0f} MB for CarRacing, whose {} episodes",
      J(EXAMPLES, "breakout/peak_rss_mb_process"), Code("examples/breakout/manifest.yaml", r"^data:\s*\n\s+episodes: (\d+)"),
      J(EXAMPLES, "carracing/peak_rss_mb_process"), Code("examples/carracing/manifest.yaml", r"^data:\s*\n\s+episodes: (\d+)")),
    F("It is the weaker of the two: the black box itself, taking at random any action it values within {:.0%} of its best, scores {:.0%} on it "
      "and {:.1%} on exact agreement, and its reward falls from {:.1f} to {:.1f}; taking any within {:.1%}, it agrees exactly on {:.1%} and "
      "scores {:.1f} ({} episodes on the LunarLander DQN; [benchmarks/NEAR_TIES.md](benchmarks/NEAR_TIES.md), `python benchmarks/bench_near_ties.py`).",
      Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE"), J(NEAR_TIES, f"{LUNAR_DQN}/policies/margin=0.01/near_tie"),
      J(NEAR_TIES, f"{LUNAR_DQN}/policies/margin=0.01/value"), J(NEAR_TIES, f"{LUNAR_DQN}/black_box_reward/mean"),
      J(NEAR_TIES, f"{LUNAR_DQN}/policies/margin=0.01/reward/mean"), J(NEAR_TIES, f"{LUNAR_DQN}/policies/margin=0.001/margin"),
      J(NEAR_TIES, f"{LUNAR_DQN}/policies/margin=0.001/value"), J(NEAR_TIES, f"{LUNAR_DQN}/policies/margin=0.001/reward/mean"), J(NEAR_TIES, "long_run")),
    # Value-based and unseen agents (bench_fidelity.py, bench_unseen.py)
    F("agrees with it on {:.1%} of the states it visits when it drives ({:.1%} within {:.0%} of the best Q-value) and scores {:.1f} against the black "
      "box's {:.1f}; the paper authors' training loop, {:.1%} ({:.1%}) and {:.1f}. pwconvert's DAgger rounds ({}, each round's mean "
      "over its episodes, measured while driving; round {}'s wrapper is kept) end at {:.1%} agreement, {:.1%} within {:.0%}, and a reward of {:.1f} against the black box's {:.1f}",
      J(FIDELITY, f"{LUNAR_DQN}/pwconvert_first_fit/on_policy/value"), J(FIDELITY, f"{LUNAR_DQN}/pwconvert_first_fit/on_policy/near_tie"),
      J(FIDELITY, f"{LUNAR_DQN}/pwconvert_first_fit/on_policy/near_tie_margin"), J(FIDELITY, f"{LUNAR_DQN}/pwconvert_first_fit/on_policy/reward/mean"),
      J(FIDELITY, f"{LUNAR_DQN}/black_box_reward/mean"),
      J(FIDELITY, f"{LUNAR_DQN}/authors_loop/on_policy/value"), J(FIDELITY, f"{LUNAR_DQN}/authors_loop/on_policy/near_tie"),
      J(FIDELITY, f"{LUNAR_DQN}/authors_loop/on_policy/reward/mean"),
      Rounds(J(FIDELITY, f"{LUNAR_DQN}/pwconvert_dagger/rounds")), J(FIDELITY, f"{LUNAR_DQN}/pwconvert_dagger/kept_round"),
      J(FIDELITY, f"{LUNAR_DQN}/pwconvert_dagger/on_policy/value"), J(FIDELITY, f"{LUNAR_DQN}/pwconvert_dagger/on_policy/near_tie"),
      J(FIDELITY, f"{LUNAR_DQN}/pwconvert_dagger/on_policy/near_tie_margin"), J(FIDELITY, f"{LUNAR_DQN}/pwconvert_dagger/on_policy/reward/mean"),
      J(FIDELITY, f"{LUNAR_DQN}/black_box_reward/mean")),
    F("How a wrap of this agent ends varies with the training seed ([benchmarks/DAGGER.md](benchmarks/DAGGER.md), `python benchmarks/bench_dagger.py`): "
      "with the paper's setup, over {} seeds the kept wrapper agrees with it on {:.1%} ± {:.1%} of the states it visits ({:.1%}-{:.1%}), {:.1%} within {:.0%} of the best "
      "Q-value, and scores {:.1f} ± {:.1f} against the black box's {:.1f} on the 30 evaluation episodes, within 5% of it at {} of the {} seeds. "
      "Thirty episodes cannot settle a 5% bound on this agent: the black box's own mean is {:.1f} over its first 30 and {:.1f} over {}. Over "
      "those {} the kept wrappers score {:.1f} ± {:.1f}, within 5% at {} of the {} seeds, and a wrapper's return minus the black box's, "
      "paired by seed, is {:.1f} ± {:.1f} ({:.1f} to {:.1f}): a gap beyond its standard error, under 5% of the black box's mean. "
      "The LunarLander PPO agent's wrap barely moves: {:.2%} ± {:.2%} on-policy, {:.1f} ± {:.1f} against {:.1f}.",
      J(DAGGER, f"{DQN_PAPER}/over_seeds/count"), J(DAGGER, f"{DQN_PAPER}/over_seeds/on_policy/mean"), J(DAGGER, f"{DQN_PAPER}/over_seeds/on_policy/standard_error"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/on_policy/min"), J(DAGGER, f"{DQN_PAPER}/over_seeds/on_policy/max"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/near_tie/mean"), Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/reward/mean"), J(DAGGER, f"{DQN_PAPER}/over_seeds/reward/standard_error"), J(DAGGER, f"{DQN_PAPER}/black_box_reward/mean"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/within_bound"), J(DAGGER, f"{DQN_PAPER}/over_seeds/count"),
      J(DAGGER, f"{DQN_PAPER}/black_box_reward/mean"), J(DAGGER, f"{DQN_PAPER}/black_box_long_run/mean"), J(DAGGER, "long_run"), J(DAGGER, "long_run"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/long_run_reward/mean"), J(DAGGER, f"{DQN_PAPER}/over_seeds/long_run_reward/standard_error"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/long_run_within_bound"), J(DAGGER, f"{DQN_PAPER}/over_seeds/count"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/long_run_difference/mean"), J(DAGGER, f"{DQN_PAPER}/over_seeds/long_run_difference/standard_error"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/long_run_difference/min"), J(DAGGER, f"{DQN_PAPER}/over_seeds/long_run_difference/max"),
      J(DAGGER, f"{LUNAR_PPO}/over_seeds/on_policy/mean"), J(DAGGER, f"{LUNAR_PPO}/over_seeds/on_policy/standard_error"),
      J(DAGGER, f"{LUNAR_PPO}/over_seeds/reward/mean"), J(DAGGER, f"{LUNAR_PPO}/over_seeds/reward/standard_error"), J(DAGGER, f"{LUNAR_PPO}/black_box_reward/mean")),
    F("The PPO agents are decisive and need little of this: {:.2%} (LunarLander) and {:.2%} (CartPole) on-policy agreement.",
      J(FIDELITY, f"{LUNAR_PPO}/pwconvert_dagger/on_policy/value"), J(FIDELITY, f"{CARTPOLE_PPO}/pwconvert_dagger/on_policy/value")),
    F("The example's own manifest, four prototypes per action ({} in all), gives the heads room to follow the DQN. Over the same {} seeds "
      "(DAGGER.md's `dqn` case) the kept wrappers agree with the agent on {:.1%} ± {:.1%} of their own training states, against {:.1%} ± {:.1%} "
      "with the paper's setup, and on {:.1%} ± {:.1%} of the states they visit ({:.1%} within {:.0%} of the best Q-value). They score "
      "{:.1f} ± {:.1f} on the {} evaluation episodes, within 5% at {} of the {} seeds, and {:.1f} ± {:.1f} over {} (minus the black box, paired "
      "by seed, {:.1f} ± {:.1f}), for {:.0f} s of training per seed on average against {:.0f} s. The issue's bar for a value-based agent is at "
      "least {:.0%} exact on-policy agreement, or at least {:.0%} within 1% of the best action value with at least {:.0%} exact, and the "
      "30-episode reward within 5% of the black box's. Exact agreement reaches {:.0%} at {} of the {} seeds ({:.1%} at most); the bar, one "
      "way or the other, holds at {} of the {} seeds, the default training seed {} among them ({:.1%} exact, {:.1%} within 1%, {:.1f} "
      "against {:.1f}).",
      J(DAGGER, f"{DQN_EXAMPLE}/prototypes"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/count"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/training/mean"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/training/standard_error"),
      J(DAGGER, f"{DQN_PAPER}/over_seeds/training/mean"), J(DAGGER, f"{DQN_PAPER}/over_seeds/training/standard_error"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/on_policy/mean"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/on_policy/standard_error"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/near_tie/mean"), Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/reward/mean"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/reward/standard_error"), J(DAGGER, "episodes"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/within_bound"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/count"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/long_run_reward/mean"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/long_run_reward/standard_error"), J(DAGGER, "long_run"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/long_run_difference/mean"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/long_run_difference/standard_error"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/seconds/mean"), J(DAGGER, f"{DQN_PAPER}/over_seeds/seconds/mean"),
      J(DAGGER, "value_bar/exact"), J(DAGGER, "value_bar/near_tie"), J(DAGGER, "value_bar/with_exact"),
      J(DAGGER, "value_bar/exact"),
      Calc(lambda seeds, bar: sum(s["on_policy"]["value"] >= bar for s in seeds), (J(DAGGER, f"{DQN_EXAMPLE}/seeds"), J(DAGGER, "value_bar/exact"))),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/count"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/on_policy/max"),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/meets_bar"), J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/count"),
      only_if(J(DAGGER, f"{DQN_EXAMPLE}/seeds/0/seed"), J(DAGGER, f"{DQN_EXAMPLE}/seeds/0/meets_bar")), J(DAGGER, f"{DQN_EXAMPLE}/seeds/0/on_policy/value"), J(DAGGER, f"{DQN_EXAMPLE}/seeds/0/on_policy/near_tie"),
      J(DAGGER, f"{DQN_EXAMPLE}/seeds/0/on_policy/reward/mean"), J(DAGGER, f"{DQN_EXAMPLE}/black_box_reward/mean")),
    F("It also splits each seed's 30-episode gap at every episode's first different action (`pwconvert evaluate --attribute`): at seed {}, which "
      "misses the reward bound, {:.1f} ± {:.1f} of its {:.1f} is the agent's own play after that action and {:.1f} ± {:.1f} the wrapper's later play, "
      "every one of the {} episodes differing.",
      *(J(DAGGER, f"{DQN_EXAMPLE}/seeds/within_bound=False/{path}")  # the one seed that misses the reward bound
        for path in ("seed", "reward_attribution/first_difference/mean", "reward_attribution/first_difference/se", "on_policy/reward_difference/mean",
                     "reward_attribution/later_play/mean", "reward_attribution/later_play/se")),
      Calc(lambda a: a["episodes"] if a["differing"] == a["episodes"] else f"{a['differing']} of {a['episodes']}",
           (J(DAGGER, f"{DQN_EXAMPLE}/seeds/within_bound=False/reward_attribution"),))),
    F("Agreement does not settle that bound: DAGGER.md also drives every round's wrapper, kept or not, through the same {} episodes, and of the "
      "{} wrappers that meet the bar's agreement part, {} meet the reward bound, their reward minus the black box's ranging from {:.1f} to {:+.1f}.",
      J(DAGGER, "episodes"), J(DAGGER, f"{DQN_EXAMPLE}/every_round/meet_agreement_bar"), J(DAGGER, f"{DQN_EXAMPLE}/every_round/of_them_within_bound"),
      J(DAGGER, f"{DQN_EXAMPLE}/every_round/of_them_difference/min"), J(DAGGER, f"{DQN_EXAMPLE}/every_round/of_them_difference/max")),
    F("Pooled over states with a patience of 2, DAgger's rule before, the rounds end before the budget at {} of the {} seeds, and the wrappers "
      "kept meet the bar at {} ({:.1%} exact on average, against {:.1%}); with a patience of {} the pooled figure keeps the same rounds as the "
      "mean over episodes. So on this agent the gain is in running the rounds out, which the mean over episodes does at a patience of {}: its "
      "standard error, averaged over the rounds, is {:.1f} points against {:.1f} pooled.",
      Calc(lambda rule, budget: sum(last < budget for last in rule["last"]), (_rule("pooled", 2), Code("pwconvert/manifest/__init__.py", r"^    dagger: int = (\d+)"))),
      J(DAGGER, f"{DQN_EXAMPLE}/over_seeds/count"), Calc(lambda rule: rule["meets_bar"], (_rule("pooled", 2),)),
      Calc(lambda rule: rule["on_policy"], (_rule("pooled", 2),)), Calc(lambda rule: rule["on_policy"], (_rule("per_episode", 2),)),
      only_if(Calc(lambda rule: rule["patience"], (_rule("pooled", 3),)), Calc(lambda a, b: a["kept"] == b["kept"], (_rule("pooled", 3), _rule("per_episode", 2)))),
      Code("pwconvert/manifest/__init__.py", r"^    dagger_patience: int = (\d+)"),
      Percent(J(DAGGER, f"{DQN_EXAMPLE}/measured_se/per_episode")), Percent(J(DAGGER, f"{DQN_EXAMPLE}/measured_se/pooled"))),
    F("An SB3 DQN agrees with it on {:.2%} of the states it visits ({:.2%} within {:.0%} of the best Q-value) and scores {:.1f} against the agent's {:.1f}; "
      "with init's first prototype per action only, {:.2%} and {:.1f}.",
      J(UNSEEN, f"{DQN_INIT}/fidelity/on_policy"), J(UNSEEN, f"{DQN_INIT}/fidelity/on_policy_near_tie"),
      Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE"), J(UNSEEN, f"{DQN_INIT}/evaluation/pwnet/mean"),
      J(UNSEEN, f"{DQN_INIT}/evaluation/black_box/mean"),
      J(UNSEEN, f"agents/dqn/{ONE}/fidelity/on_policy"), J(UNSEEN, f"agents/dqn/{ONE}/evaluation/pwnet/mean")),
    F("An SB3 A2C: {:.2%}, and {:.1f} against {:.1f}. An sb3-contrib QR-DQN: {:.2%} ({:.2%} within {:.0%}), and {:.1f} against {:.1f}; "
      "with one prototype per action, {:.2%}.",
      J(UNSEEN, f"{A2C_INIT}/fidelity/on_policy"), J(UNSEEN, f"{A2C_INIT}/evaluation/pwnet/mean"), J(UNSEEN, f"{A2C_INIT}/evaluation/black_box/mean"),
      J(UNSEEN, f"{QRDQN_INIT}/fidelity/on_policy"), J(UNSEEN, f"{QRDQN_INIT}/fidelity/on_policy_near_tie"), Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE"),
      J(UNSEEN, f"{QRDQN_INIT}/evaluation/pwnet/mean"), J(UNSEEN, f"{QRDQN_INIT}/evaluation/black_box/mean"), J(UNSEEN, f"agents/qrdqn/{ONE}/fidelity/on_policy")),
    F("which writes `agent.q_values: true`): {:.2%} ({:.2%} within {:.0%}), and {:.1f} against {:.1f}; with one prototype per action, {:.2%}.",
      J(UNSEEN, f"{DUELING_INIT}/fidelity/on_policy"), J(UNSEEN, f"{DUELING_INIT}/fidelity/on_policy_near_tie"), Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE"),
      J(UNSEEN, f"{DUELING_INIT}/evaluation/pwnet/mean"), J(UNSEEN, f"{DUELING_INIT}/evaluation/black_box/mean"), J(UNSEEN, f"agents/dueling/{ONE}/fidelity/on_policy")),
    F("the value-based agents agree exactly less often (DQN {:.2%}, QR-DQN {:.2%}, the dueling net {:.2%}; the A2C {:.2%} against {:.2%}) at the same near-tie "
      "agreement, and the black box's confidence at their least sure prototype ranks {:.1%}, {:.1%} and {:.1%} of the way up its visited states, "
      "against {:.1%}, {:.1%} and {:.1%} with `confident`.",
      *(J(UNSEEN, f"agents/{a}/{CLASS_MEAN}/fidelity/on_policy") for a in ("dqn", "qrdqn", "dueling", "a2c")), J(UNSEEN, f"{A2C_INIT}/fidelity/on_policy"),
      *(least_confidence(f"agents/{a}/{wraps}") for wraps in (CLASS_MEAN, ONE) for a in ("dqn", "qrdqn", "dueling"))),
    F("On Acrobot-v1, which no example uses, an SB3 DQN agrees with its wrapper on {:.2%} of the states the wrapper visits ({:.2%} within {:.0%} "
      "of the best Q-value) and scores {:.1f} against the agent's {:.1f}. An SB3 PPO agrees on {:.2%}, but scores {:.1f} against the agent's {:.1f} "
      "on the {} evaluation episodes (paired by seed, {:.1f} ± {:.1f}): outside the issue's 5% bound on that statistic.",
      J(UNSEEN, f"{ACROBOT_DQN_INIT}/fidelity/on_policy"), J(UNSEEN, f"{ACROBOT_DQN_INIT}/fidelity/on_policy_near_tie"),
      Const("pwconvert/pipeline/fidelity.py", "NEAR_TIE"), J(UNSEEN, f"{ACROBOT_DQN_INIT}/evaluation/pwnet/mean"),
      J(UNSEEN, f"{ACROBOT_DQN_INIT}/evaluation/black_box/mean"), J(UNSEEN, f"{ACROBOT_PPO_INIT}/fidelity/on_policy"),
      outside_bound(ACROBOT_PPO_INIT), J(UNSEEN, f"{ACROBOT_PPO_INIT}/evaluation/black_box/mean"), J(UNSEEN, f"{ACROBOT_PPO_INIT}/evaluation/episodes"),
      J(UNSEEN, f"{ACROBOT_PPO_INIT}/evaluation/reward_difference/mean"), J(UNSEEN, f"{ACROBOT_PPO_INIT}/evaluation/reward_difference/se")),
    F("`wrap` prints that command when the\nbundle's mean reward is more than {:.0%} below the black box's.", Const("pwconvert/pipeline/attribution.py", "GAP_HINT")),
    F("`pwconvert evaluate --attribute` splits that gap: {:.1f} ± {:.1f} is what the agent itself returns after the wrapper's first different "
      "action (the episode replayed through it, then the agent drives), and {:.1f} ± {:.1f} is the wrapper's later play; {} of the {} episodes "
      "differ. In the worst of them the first different action comes where the agent's logits for its own action and the wrapper's differ by "
      "{:.3f}, and after it the agent itself scores {:.0f} where its own path scores {:.0f}.",
      *(J(UNSEEN, f"{ACROBOT_PPO_INIT}/reward_attribution/{part}/{k}") for part in ("first_difference", "later_play") for k in ("mean", "se")),
      J(UNSEEN, f"{ACROBOT_PPO_INIT}/reward_attribution/differing"), J(UNSEEN, f"{ACROBOT_PPO_INIT}/reward_attribution/episodes"),
      Calc(lambda e: e["black_box_outputs"][e["black_box_action"]] - e["black_box_outputs"][e["bundle_action"]], (costliest(ACROBOT_PPO_INIT),)),
      Calc(lambda e: e["black_box_after"], (costliest(ACROBOT_PPO_INIT),)), Calc(lambda e: e["black_box_return"], (costliest(ACROBOT_PPO_INIT),))),
    F("An sb3-contrib TQC on Pendulum-v1 (a continuous torque), wrapped from init's two ideal-action prototypes: on-policy MSE {:.2g}, "
      "and {:.1f} against the agent's {:.1f} (paired by seed, {:.2f} ± {:.2f}).",
      J(UNSEEN, f"{TQC_INIT}/fidelity/on_policy"), J(UNSEEN, f"{TQC_INIT}/evaluation/pwnet/mean"), J(UNSEEN, f"{TQC_INIT}/evaluation/black_box/mean"),
      J(UNSEEN, f"{TQC_INIT}/evaluation/reward_difference/mean"), J(UNSEEN, f"{TQC_INIT}/evaluation/reward_difference/se")),
    # The paper's baselines (reproduce.py)
    F("regenerates the three tables in [`benchmarks/reproduce/TABLES.md`](benchmarks/reproduce/TABLES.md) ({} runs x {} episodes, about {:.1f} minutes):",
      J(TABLES.format("cartpole"), "runs"), J(TABLES.format("cartpole"), "episodes"),
      Minutes(Calc(lambda *s: sum(s), tuple(J(TABLES.format(d), "seconds") for d in ("cartpole", "lunarlander", "pendulum"))))),
    table_row("CartPole-v1, accuracy", "cartpole", ("{:.2%}", "{:.2%}", "{:.1%}", "{:.1%}")),
    table_row("LunarLander-v3, accuracy", "lunarlander", ("{:.2%}", "{:.1%}", "{:.1%}", "{:.1%}")),
    table_row("Pendulum-v1, MSE", "pendulum", ("{:.2g}", "{:.2f}", "{:.2f}", "{:.2f}")),
    F("on CartPole PW-Net and PW-Net\\* tie ({:.2f} ± {:.2f} and {:.2f} ± {:.2f})",
      *(Percent(J(TABLES.format("cartpole"), f"rows/method={m}/fidelity/{k}")) for m in ("pwnet", "pwnet-star") for k in ("mean", "se"))),
    # Performance (benchmarks/run.py, bench_fidelity.py, bench_pixels.py)
    F("`python benchmarks/run.py` (about {:.1f} minutes here)", Minutes(J(RESULTS, "benchmark_seconds"))),
    F("pwconvert's default fit takes {:.0f}x (CartPole PPO), {:.0f}x (LunarLander PPO), {:.0f}x (LunarLander DQN) and {:.0f}x (the dueling net) "
      "less time.",
      speedup(CARTPOLE_PPO), speedup(LUNAR_PPO), speedup(LUNAR_DQN), speedup(DUELING)),
    F("Over {} training seeds its held-out accuracy is {:.2%} ± {:.2%} against the authors' {:.2%} ± {:.2%} on CartPole PPO, {:.2%} ± {:.2%} against "
      "the authors' {:.2%} ± {:.2%} on LunarLander PPO and {:.2%} ± {:.2%} against the authors' {:.2%} ± {:.2%} on the dueling net; on the DQN, whose "
      "near-tied values make a fit's accuracy vary by several points, {:.2%} ± {:.2%} against the authors' {:.2%} ± {:.2%} ({:.2%} after DAgger).",
      Calc(len, (J(FIDELITY, f"{LUNAR_DQN}/seeds/seeds"),)),
      *(J(FIDELITY, f"{case}/seeds/{trainer}_mean/{key}") for case in (CARTPOLE_PPO, LUNAR_PPO, DUELING, LUNAR_DQN)
        for trainer in ("pwconvert_first_fit", "authors_loop") for key in ("held_out", "standard_error")),
      J(FIDELITY, f"{LUNAR_DQN}/pwconvert_dagger/held_out")),
    F("All four meet the time both at this run's first seed and by the mean of its {} seeds (nearest the bound: the DQN at {:.0f}x at the first "
      "seed, LunarLander PPO at {:.0f}x by the mean)",
      Calc(len, (J(FIDELITY, f"{LUNAR_DQN}/seeds/seeds"),)), nearest_bound(LUNAR_DQN, first_seed=True), nearest_bound(LUNAR_PPO, first_seed=False)),
    F("learning the Q-values instead of the actions alone ({:.2%} ± {:.2%} over the same seeds)",
      J(FIDELITY, f"{LUNAR_DQN}/seeds/pwconvert_actions_alone_mean/held_out"), J(FIDELITY, f"{LUNAR_DQN}/seeds/pwconvert_actions_alone_mean/standard_error")),
    F("Over {} training seeds ([`benchmarks/SCHEDULES.md`](benchmarks/SCHEDULES.md), `python benchmarks/bench_schedules.py`), the polish lifts "
      "the default fit from {:.2%} to {:.2%} on CartPole PPO and from {:.2%} to {:.2%} on LunarLander PPO, and leaves the DQN at {:.2%}. No single "
      "change to the schedule meets the authors' means on every agent: none reaches CartPole PPO's {:.3%} (a learning-rate decay of 0.85 comes "
      "nearest, {:.3%}, and lowers the DQN to {:.2%}); a learning rate of 0.01 with a decay of 0.88 gives LunarLander PPO {:.2%} and the DQN {:.2%}.",
      J(SCHEDULES, "seeds"), J(SCHEDULES, f"{CARTPOLE_PPO}/schedules/no polish/held_out"), J(SCHEDULES, f"{CARTPOLE_PPO}/schedules/default/held_out"),
      J(SCHEDULES, f"{LUNAR_PPO}/schedules/no polish/held_out"), J(SCHEDULES, f"{LUNAR_PPO}/schedules/default/held_out"),
      J(SCHEDULES, f"{LUNAR_DQN}/schedules/default/held_out"), J(SCHEDULES, f"{CARTPOLE_PPO}/authors_loop/held_out"),
      J(SCHEDULES, f"{CARTPOLE_PPO}/schedules/decay 0.85/held_out"), J(SCHEDULES, f"{LUNAR_DQN}/schedules/decay 0.85/held_out"),
      J(SCHEDULES, f"{LUNAR_PPO}/schedules/lr 0.01, decay 0.88/held_out"), J(SCHEDULES, f"{LUNAR_DQN}/schedules/lr 0.01, decay 0.88/held_out")),
    F("Beside a busy process, one training thread took {:.2f} s and two {:.1f} s (idle: {:.2f} and {:.2f} s)",
      J(FIDELITY, "threads/one busy process, 1 thread"), J(FIDELITY, "threads/one busy process, 2 threads"),
      J(FIDELITY, "threads/idle, 1 thread"), J(FIDELITY, "threads/idle, 2 threads")),
    # Passes over many states in row chunks (bench_passes)
    F("run in row chunks of {:,} // (P x D) rows", Const("pwconvert/pipeline/train.py", "CHUNK_ELEMENTS")),
    F("on synthetic latents: a gradient pass over {:,} states with {} prototypes of size {} takes {:.2f} s against {:.2f} s ({:.1f}x); a fit of "
      "one epoch and a 10-iteration polish on {:,} states takes {:.1f} s against {:.1f} s ({:.1f}x) and peaks at {:.0f} MB against {:.0f} MB, and "
      "with {} prototypes on {:,} states {:.1f} s against {:.1f} s ({:.1f}x), peaking at {:.0f} MB against {:.0f} MB.",
      J(PASSES, "passes/rows=140000/rows"), J(PASSES, "passes/rows=140000/prototypes"), J(PASSES, "passes/rows=140000/prototype_size"),
      J(PASSES, "passes/rows=140000/row_chunks/gradient_seconds"), J(PASSES, "passes/rows=140000/65536-row chunks/gradient_seconds"),
      Ratio(J(PASSES, "passes/rows=140000/65536-row chunks/gradient_seconds"), J(PASSES, "passes/rows=140000/row_chunks/gradient_seconds")),
      *(v for states in (200000, 60000) for v in (
          *((J(PASSES, f"fits/states={states}/prototypes"),) if states == 60000 else ()),
          J(PASSES, f"fits/states={states}/states"), J(PASSES, f"fits/states={states}/row_chunks/seconds"),
          J(PASSES, f"fits/states={states}/65536-row chunks/seconds"),
          Ratio(J(PASSES, f"fits/states={states}/65536-row chunks/seconds"), J(PASSES, f"fits/states={states}/row_chunks/seconds")),
          J(PASSES, f"fits/states={states}/row_chunks/peak_mb"), J(PASSES, f"fits/states={states}/65536-row chunks/peak_mb")))),
    F("16 environments stepped together reach {:.0%} (CartPole) and {:.0%} (LunarLander) of the environment's own speed with random actions, "
      "{:.1f}-{:.1f}x a naive one-environment torch loop.",
      J(RESULTS, "collection/CartPole-v1/ratio_to_raw_16_envs"), J(RESULTS, "collection/LunarLander-v3/ratio_to_raw_16_envs"),
      Min(J(RESULTS, "collection/CartPole-v1/ratio_to_naive_16_envs"), J(RESULTS, "collection/LunarLander-v3/ratio_to_naive_16_envs")),
      Max(J(RESULTS, "collection/CartPole-v1/ratio_to_naive_16_envs"), J(RESULTS, "collection/LunarLander-v3/ratio_to_naive_16_envs"))),
    F("at batch 1: {:.0f} us (CartPole) and {:.0f} us (LunarLander) per call, {:.1f}x and {:.1f}x the black box exported alone ({:.1f} and {:.1f} us, "
      "of which {:.1f} us is onnxruntime's fixed cost per call): the wrapper adds {}-{} graph nodes at about {:.1f}-{:.1f} us each at this size",
      J(RESULTS, "inference/CartPole-v1/batch_1/bundle_onnx_chosen_us"), J(RESULTS, "inference/LunarLander-v3/batch_1/bundle_onnx_chosen_us"),
      J(RESULTS, "inference/CartPole-v1/batch_1/overhead_vs_black_box_onnx"), J(RESULTS, "inference/LunarLander-v3/batch_1/overhead_vs_black_box_onnx"),
      J(RESULTS, "inference/CartPole-v1/batch_1/black_box_onnx_chosen_us"), J(RESULTS, "inference/LunarLander-v3/batch_1/black_box_onnx_chosen_us"),
      J(RESULTS, "inference/fixed_cost_us"),
      Min(extra_nodes("CartPole-v1"), extra_nodes("LunarLander-v3")), Max(extra_nodes("CartPole-v1"), extra_nodes("LunarLander-v3")),
      Min(node_cost("CartPole-v1"), node_cost("LunarLander-v3")), Max(node_cost("CartPole-v1"), node_cost("LunarLander-v3"))),
    F("the last run measured the bundle at {:.2f}x the black box on onnxruntime's pool ({:.0f} against {:.0f} us) and {:.2f}x in the column timed "
      "under wrap's choice",
      Ratio(J(RESULTS, f"{CNN}/batch_1/bundle_onnx_ort_default_threads_us"), J(RESULTS, f"{CNN}/batch_1/black_box_onnx_ort_default_threads_us")),
      J(RESULTS, f"{CNN}/batch_1/bundle_onnx_ort_default_threads_us"), J(RESULTS, f"{CNN}/batch_1/black_box_onnx_ort_default_threads_us"),
      J(RESULTS, f"{CNN}/batch_1/overhead_vs_black_box_onnx")),
    F("the bundle takes {:.2f}x the CNN alone at batch 1 on the pool wrap chose (CarRacing, {:.0f} against {:.0f} us) and {:.2f}x (Breakout, {:.0f} "
      "against {:.0f} us); {:.2f}x and {:.2f}x on one thread; {:.1f}-{:.1f}x at batch 1024.",
      J(PIXELS, "carracing/batch_1/chosen/ratio"), J(PIXELS, "carracing/batch_1/chosen/bundle_us"), J(PIXELS, "carracing/batch_1/chosen/black_box_us"),
      J(PIXELS, "breakout/batch_1/chosen/ratio"), J(PIXELS, "breakout/batch_1/chosen/bundle_us"), J(PIXELS, "breakout/batch_1/chosen/black_box_us"),
      J(PIXELS, "carracing/batch_1/one_thread/ratio"), J(PIXELS, "breakout/batch_1/one_thread/ratio"),
      Min(*(J(PIXELS, f"{e}/batch_1024/{t}/ratio") for e in ("carracing", "breakout") for t in ("chosen", "one_thread", "pool"))),
      Max(*(J(PIXELS, f"{e}/batch_1024/{t}/ratio") for e in ("carracing", "breakout") for t in ("chosen", "one_thread", "pool")))),
    F("adjacent blocks' ratios scatter widely on the pool (quartiles {:.2f}-{:.2f} and {:.2f}-{:.2f}), far less on one thread ({:.2f}-{:.2f} and "
      "{:.2f}-{:.2f}).",
      *(J(PIXELS, f"{e}/batch_1/{t}/ratio_quartiles/{i}") for t in ("chosen", "one_thread") for e in ("carracing", "breakout") for i in (0, 1))),
    F("on one thread, heads of the paper's usual size 50 take {:.2f}x and {:.2f}x, of size 32 {:.2f}x and {:.2f}x, hence 32 in the pixel manifests.",
      J(PIXELS, "carracing/sweep_batch_1/50/ratio"), J(PIXELS, "breakout/sweep_batch_1/50/ratio"),
      J(PIXELS, "carracing/sweep_batch_1/32/ratio"), J(PIXELS, "breakout/sweep_batch_1/32/ratio")),
    F("one thread for a graph of fewer than {:,.0f} multiply-adds per call, counted from the graph so that load on the wrapping machine cannot "
      "flip it (the MLPs, {:.0f}-{:.0f} us, which the pool slows); above that, the pool when it runs at least {:.1f}x faster (the CNNs, {:.1f}-{:.1f}x "
      "in PIXELS.md).",
      Const("pwconvert/runtime/sessions.py", "POOL_FLOOR_MULTIPLY_ADDS"),
      J(RESULTS, "inference/CartPole-v1/batch_1/bundle_onnx_one_thread_us"), J(RESULTS, "inference/LunarLander-v3/batch_1/bundle_onnx_one_thread_us"),
      Const("pwconvert/runtime/sessions.py", "POOL_MARGIN"),
      Min(pool_speedup("carracing"), pool_speedup("breakout")), Max(pool_speedup("carracing"), pool_speedup("breakout"))),
    F("`pwconvert wrap` takes {:.1f} s (CartPole) and {:.1f} s (LunarLander) with a peak of {:.0f} and {:.0f} MB; DAgger takes {:.1f} and {:.1f} s of that",
      J(RESULTS, "wrap/cartpole/wall_seconds"), J(RESULTS, "wrap/lunarlander/wall_seconds"),
      J(RESULTS, "wrap/cartpole/peak_rss_mb_process"), J(RESULTS, "wrap/lunarlander/peak_rss_mb_process"),
      J(RESULTS, "wrap/cartpole/stages/dagger"), J(RESULTS, "wrap/lunarlander/stages/dagger")),
]

# Percentages and ratios in README that are not measurements, each with why. A passage here must appear verbatim.
ALLOWED: dict[str, str] = {
    # the paper's own figures, quoted beside ours (reproduce.py's PAPER table holds them)
    "The paper reports 200/200 with 98.69% accuracy on CartPole and 216.94 against 212.94 with 97.63% on Lunar Lander.": "paper quote",
    "| 200 of 200, 98.69% |": "paper quote (comparison table)",
    "| 216.94 vs 212.94, 97.63% |": "paper quote (comparison table)",
    # a goal the project set itself, not a measurement
    "The aim is 30x or more at no lower fidelity.": "target",
    # settings, not measurements
    "when they disagree on more than 3% and the manifest does not set": "setting (pipeline.load.BATCHNORM_DISAGREEMENT)",
}

MEASURE = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:%|x(?!\w))")
"""A percentage or an `Nx` ratio (not `96x96`, `1024x1024`)."""


@pytest.fixture(scope="module")
def readme() -> str:
    return normalize(README.read_text())


@pytest.mark.parametrize("figure", FIGURES, ids=lambda f: normalize(f.template)[:60])
def test_readme_prints_the_figure(figure: Figure, readme: str) -> None:
    expected = figure.rendered()
    if expected in readme:
        return
    found = figure.pattern().search(readme)
    where = f"README says:\n  {found.group(0)}" if found else "README has no passage of this shape (reworded? update FIGURES)"
    pytest.fail(f"README should say, from its results file:\n  {expected}\n{where}")


def test_every_percentage_and_ratio_is_accounted_for(readme: str) -> None:
    spans = [m.span() for f in FIGURES for m in f.pattern().finditer(readme)]
    for passage in ALLOWED:
        start = readme.find(normalize(passage))
        assert start >= 0, f"ALLOWED passage no longer in README: {passage!r}"
        spans += [(m.start(), m.end()) for m in re.finditer(re.escape(normalize(passage)), readme)]
    stray = [
        readme[max(0, m.start() - 60): m.end() + 20]
        for m in MEASURE.finditer(readme)
        if not any(a <= m.start() and m.end() <= b for a, b in spans)
    ]
    assert not stray, "figures in README with no results file behind them (map them in FIGURES, or ALLOWED if not a measurement):\n" + "\n".join(
        f"  ...{s}..." for s in stray)


def test_every_cited_results_file_is_written_by_a_script() -> None:
    """Each results file the mapping reads names the script that rewrites it, in the file or its Markdown twin."""
    files = {v.file for f in FIGURES for v in _leaves(f.values) if isinstance(v, J)}
    for file in sorted(files):
        path = ROOT / file
        assert path.is_file(), f"{file} is missing"
        twin = {"benchmarks/results.json": "benchmarks/RESULTS.md", "benchmarks/fidelity.json": "benchmarks/FIDELITY.md",
                "benchmarks/unseen.json": "benchmarks/UNSEEN.md", "benchmarks/pixels.json": "benchmarks/PIXELS.md",
                "benchmarks/unfamiliar.json": "benchmarks/UNFAMILIAR.md", "benchmarks/examples.json": "benchmarks/EXAMPLES.md",
                "benchmarks/schedules.json": "benchmarks/SCHEDULES.md", "benchmarks/dagger.json": "benchmarks/DAGGER.md",
                "benchmarks/near_ties.json": "benchmarks/NEAR_TIES.md", "benchmarks/passes.json": "benchmarks/PASSES.md"}.get(file)
        if twin is None:  # reproduce/results/*.json: reproduce.py writes them and TABLES.md
            assert file.startswith("benchmarks/reproduce/results/") and (ROOT / "benchmarks/reproduce/reproduce.py").is_file()
            continue
        script = re.search(r"python (benchmarks/\S+\.py)", (ROOT / twin).read_text())
        assert script and (ROOT / script.group(1)).is_file(), f"{twin} does not name an existing script that rewrites {file}"


def _leaves(values: tuple[Value, ...]):
    for v in values:
        if isinstance(v, Calc):
            yield from _leaves(v.args)
        else:
            yield v
