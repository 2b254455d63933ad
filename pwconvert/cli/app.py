"""The `pwconvert` command: each command parses its arguments and calls one library function.

Errors a user can fix (PWConvertError) become one paragraph on stderr and an exit code: 2 for bad input,
1 for a bundle that fails validation. Set PWCONVERT_DEBUG=1 to see the traceback as well.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from pwconvert import __version__
from pwconvert.cli.help import Command, Group
from pwconvert.cli.outcome import note_written
from pwconvert.errors import PWConvertError

app = typer.Typer(
    cls=Group,
    name="pwconvert",
    help="Wrap a trained RL agent in a Prototype-Wrapper Network and export an interpretable, validated ONNX bundle.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
out = Console()
err = Console(stderr=True)
T = TypeVar("T")


def _fail(exc: PWConvertError) -> NoReturn:
    """Print the error as one paragraph and exit with its code (the traceback only with PWCONVERT_DEBUG)."""
    if os.environ.get("PWCONVERT_DEBUG"):
        raise exc
    err.print(f"[bold red]error:[/] {escape(str(exc))}", markup=True, highlight=False, soft_wrap=True)
    raise typer.Exit(exc.exit_code)


def _run(action: Callable[[], T]) -> T:
    """Call the library; a PWConvertError becomes a message and its exit code (Ctrl-C: see pwconvert.cli.console)."""
    try:
        return action()
    except PWConvertError as exc:
        _fail(exc)


def _show_progress(enabled: bool) -> bool:
    """Progress goes to stderr only when it is a terminal (piped and captured output stays clean) and is not disabled."""
    return enabled and sys.stderr.isatty()


def _not_swapped(command: str, agent: Path, manifest: Path) -> None:
    """`pwconvert wrap manifest.yaml agent.pt`: say so, with the command to run, before anything reads the files."""
    from pwconvert.agents import detect_format, looks_like_manifest
    from pwconvert.errors import ManifestError

    if not looks_like_manifest(agent) or not manifest.is_file() or looks_like_manifest(manifest):
        return
    try:
        found = detect_format(manifest)
    except PWConvertError:
        return
    _fail(ManifestError(
        f"AGENT and MANIFEST look swapped: {agent} is a manifest and {manifest} a {found} checkpoint; "
        f"run pwconvert {command} {manifest} {agent} (the agent first, then the manifest)."
    ))


def _check_bundle(bundle: Path) -> None:
    """Refuse a path that is not a bundle directory with read_meta's message (did you mean out/NAME.pwnet?)."""
    from pwconvert.runtime.integrity import BUNDLE_JSON, read_meta

    if not (bundle / BUNDLE_JSON).is_file():
        _run(lambda: read_meta(bundle))


def _check_agent_option(agent: Path | None) -> None:
    """--agent must be a checkpoint: not missing, not a bundle or a bundle's model.onnx (detect_format says which)."""
    from pwconvert.agents import detect_format
    from pwconvert.errors import AgentError

    if agent is None:
        return
    if not agent.exists():
        _fail(AgentError(f"--agent {agent}: file not found. Pass the checkpoint the bundle was made from."))
    _run(lambda: detect_format(agent))


def _version(value: bool) -> None:
    if value:
        out.print(f"pwconvert {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = False,
) -> None:
    """pwconvert: interpretable RL agents as ONNX bundles."""


@app.command(cls=Command)
def wrap(
    agent: Annotated[Path, typer.Argument(help="The trained agent: TorchScript, torch.save'd module or state dict, stable-baselines3 zip, or ONNX.")],
    manifest: Annotated[Path, typer.Argument(help="The prototype manifest (YAML); see schemas/manifest.schema.json.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Directory that receives NAME.pwnet/.")] = Path("out"),
    seed: Annotated[int | None, typer.Option(help="Override the manifest's data and training seeds.")] = None,
    trust_checkpoint: Annotated[bool, typer.Option("--trust-checkpoint", help="Allow unpickling a torch.save'd module (runs code from the file).")] = False,
    vecnormalize: Annotated[Path | None, typer.Option(help="stable-baselines3 VecNormalize.save() file whose observation statistics join the graph.")] = None,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing NAME.pwnet/ (only once the new one is complete and validated).")] = False,
    repin: Annotated[bool, typer.Option("--repin", help="Accept prototypes whose chosen state differs from the manifest's sha256 pin (each is reported).")] = False,
    minari_out: Annotated[str | None, typer.Option("--minari-out", metavar="DATASET_ID", help="Also save the collected black-box data (latents in the step infos) as this Minari dataset in the local Minari root.")] = None,
    ray_address: Annotated[str | None, typer.Option("--ray-address", metavar="ADDRESS", help="The Ray cluster that data.backend: ray collects on (ray://host:10001, auto); default: a local Ray instance.")] = None,
) -> None:
    """Collect data with the black box, train the wrapper, export and validate NAME.pwnet/."""
    _not_swapped("wrap", agent, manifest)

    def run_wrap() -> Any:
        from pwconvert.pipeline.wrap import wrap  # torch and friends: seconds of importing, interruptible like the rest

        return wrap(agent, manifest, output, seed=seed, trust=trust_checkpoint, show_progress=_show_progress(progress), vecnormalize=vecnormalize, force=force, repin=repin,
                    minari_out=minari_out, ray_address=ray_address)

    result = _run(run_wrap)
    note_written(result.bundle)
    out.print(_wrap_table(result))
    out.print(f"bundle: [bold]{result.bundle}[/]  (validated: {len(result.validation.checks)} checks passed)")
    from pwconvert.pipeline.attribution import gap_hint

    evaluate = f"pwconvert evaluate {result.bundle} --agent {agent}" + (" --trust-checkpoint" if trust_checkpoint else "") + (f" --vecnormalize {vecnormalize}" if vecnormalize else "")
    hint = gap_hint(result.evaluation or {}, result.metric == "accuracy", evaluate)
    if hint:
        out.print(hint, highlight=False, markup=False, soft_wrap=True)


def _add_on_policy_details(table: Table, score: dict[str, Any], episodes: int) -> None:
    """The rows under an on-policy figure (wrap's and evaluate's tables): near-tie agreement, worst episodes."""
    from pwconvert.explain.card import worst_episodes_row

    if "near_tie" in score:
        table.add_row(f"  within {100 * score['near_tie_margin']:.0f}% of the best action value", f"{100 * score['near_tie']:.2f}%")
    if worst := worst_episodes_row(score, episodes):
        table.add_row(f"  {worst[0]}", worst[1])


def _wrap_table(result: Any) -> Table:
    from pwconvert.explain.card import dagger_figures, difference_text, on_policy_text

    table = Table(title="pwconvert wrap", show_header=True, header_style="bold")
    table.add_column("measure")
    table.add_column("value", justify="right")
    as_text = (lambda v: f"{100 * v:.2f}%") if result.metric == "accuracy" else (lambda v: f"{v:.4g}")
    if result.evaluation:  # the headline: fidelity where the bundle itself drives
        ev = result.evaluation
        score = ev["on_policy"]
        table.add_row(f"[bold]on-policy {result.metric}[/] (bundle drives, {score['states']} states)", f"[bold]{on_policy_text(score)}[/]")
        _add_on_policy_details(table, score, ev["episodes"])
        explored = f", epsilon {ev['epsilon']:g}" if ev.get("epsilon") else ""
        table.add_row(f"reward, bundle ({ev['episodes']} episodes{explored})", f"{ev['pwnet']['mean']:.2f} ± {ev['pwnet']['se']:.2f}")
        table.add_row("reward, black box (same seeds)", f"{ev['black_box']['mean']:.2f} ± {ev['black_box']['se']:.2f}")
        table.add_row("reward minus black box (paired by seed)", difference_text(ev.get("reward_difference")))
    for split in ("test", "val", "train"):
        if split in result.fidelity:
            label = {"train": "training", "val": "validation", "test": "held-out"}[split]
            table.add_row(f"{label} {result.metric} (black-box episodes)", as_text(result.fidelity[split]))
    if len(result.dagger) > 1:
        table.add_row(f"on-policy {result.metric} per DAgger round, its episodes' mean", " -> ".join(map(as_text, dagger_figures(result.dagger)[0])))
    worst = max(result.export.max_abs_diff.values())
    table.add_row("ONNX vs torch, max |diff|", f"{worst:.2g} ({100 * result.export.tolerance_used:.0f}% of tolerance)")
    for stage, seconds in result.timings.items():
        table.add_row(f"time: {stage} (peak memory so far)", f"{seconds:.2f} s ({result.peak_rss_mb[stage]:.0f} MB)")
    table.add_row("time: all stages", f"{sum(result.timings.values()):.2f} s")
    return table


@app.command(cls=Command)
def validate(
    bundle: Annotated[Path, typer.Argument(help="A NAME.pwnet directory.")],
    agent: Annotated[Path | None, typer.Option(help="Also check fidelity against this black box on fresh rollouts.")] = None,
    trust_checkpoint: Annotated[bool, typer.Option("--trust-checkpoint", help="Allow unpickling the --agent file.")] = False,
    vecnormalize: Annotated[Path | None, typer.Option(help="The --agent's VecNormalize.save() file, if it was wrapped with one.")] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Fresh episodes for the --agent check.")] = 10,
    progress: Annotated[bool, typer.Option(help="Show progress (the --agent episodes).")] = True,
) -> None:
    """Check a bundle: schema, hashes, ONNX, test vectors, prototypes, action space. Exit 0 pass, 1 fail, 2 bad input."""
    from pwconvert.pipeline.validate import validate_bundle

    _check_bundle(bundle)
    _check_agent_option(agent)
    show = _show_progress(progress)
    report = _run(lambda: validate_bundle(bundle, agent=agent, trust=trust_checkpoint, episodes=episodes, vecnormalize=vecnormalize, show_progress=show))
    for line, check in zip(report.text().splitlines(), report.checks):
        out.print(line, style=None if check.passed else "bold red", highlight=False, soft_wrap=True, markup=False)
    out.print(report.text().splitlines()[-1], style="green" if report.passed else "bold red", highlight=False, markup=False, soft_wrap=True)
    raise typer.Exit(0 if report.passed else 1)


@app.command(cls=Command)
def evaluate(
    bundle: Annotated[Path, typer.Argument(help="A NAME.pwnet directory.")],
    agent: Annotated[Path | None, typer.Option(help="The black box: run on the same seeds, and label the states the bundle visits.")] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes of each policy.")] = 30,
    seed: Annotated[int, typer.Option(min=0, help="Episode k is reset with seed + k (the default is wrap's evaluation seed).")] = 1_000_000,
    epsilon: Annotated[float | None, typer.Option(min=0.0, max=1.0, help="Explore: each step executes a seeded random action with this probability, the same draws for the bundle and the black box (default: the evaluation.epsilon the bundle was wrapped with, else 0).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON (schemas/evaluation.schema.json).")] = False,
    record: Annotated[bool, typer.Option(help="Store the result in the bundle's metrics (re-hashed).")] = True,
    trust_checkpoint: Annotated[bool, typer.Option("--trust-checkpoint", help="Allow unpickling the --agent file.")] = False,
    vecnormalize: Annotated[Path | None, typer.Option(help="The --agent's VecNormalize.save() file.")] = None,
    attribute: Annotated[bool, typer.Option("--attribute", help="Split the reward difference at each episode's first action that is not the black box's: what the black box itself returns after that action, and what the bundle's later play adds (needs --agent and discrete actions; replays the differing episodes).")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """Reward of the bundle's ONNX policy (and, with --agent, of the black box on the same seeds) and fidelity."""
    import json

    from pwconvert.explain.card import attribution_rows, difference_text, on_policy_text
    from pwconvert.pipeline.evaluate import RECORDED, evaluate_bundle

    _check_bundle(bundle)
    _check_agent_option(agent)
    result = _run(lambda: evaluate_bundle(bundle, agent, episodes, seed, trust_checkpoint, vecnormalize, record, show_progress=_show_progress(progress and not as_json), epsilon=epsilon,
                                         attribute=attribute))
    if record:  # on stderr, so that --json's stdout stays one JSON document
        err.print(f"updated {bundle}: {RECORDED} (--no-record leaves the bundle untouched)", highlight=False, soft_wrap=True, markup=False)
    if as_json:
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
        return
    explored = f", epsilon {result['epsilon']:g}" if result.get("epsilon") else ""
    table = Table(title=f"pwconvert evaluate {result['bundle']} ({result['episodes']} episodes from seed {result['seed']}{explored})")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_row("reward, bundle", f"{result['bundle_reward']['mean']:.2f} ± {result['bundle_reward']['se']:.2f}")
    if "black_box_reward" in result:
        table.add_row("reward, black box (same seeds)", f"{result['black_box_reward']['mean']:.2f} ± {result['black_box_reward']['se']:.2f}")
        table.add_row("reward minus black box (paired by seed)", difference_text(result.get("reward_difference")))
        if "reward_attribution" in result:
            for name, value in attribution_rows(result["reward_attribution"]):
                table.add_row(name, value)
        fid = result["fidelity"]
        table.add_row(f"{fid['metric']} vs black box, visited states", on_policy_text(fid))
        _add_on_policy_details(table, fid, result["episodes"])
    if result["unfamiliar_rate"] is not None:
        table.add_row("states flagged unfamiliar", f"{100 * result['unfamiliar_rate']:.1f}%")
    table.add_row("states visited", str(result["states"]))
    out.print(table)


@app.command(cls=Command)
def compare(
    agent: Annotated[Path, typer.Argument(help="The black box checkpoint.")],
    manifest: Annotated[Path, typer.Argument(help="The manifest: data, prototypes, W' and training settings for every method.")],
    methods: Annotated[str, typer.Option(help="Comma-separated: pwnet, pwnet-star, kmeans, viper, random-prototypes.")] = "pwnet,pwnet-star,kmeans,viper,random-prototypes",
    runs: Annotated[int, typer.Option(min=1, help="Trainings per method, with seeds training.seed + r.")] = 5,
    episodes: Annotated[int, typer.Option(min=1, help="Evaluation episodes per run (the same for every method).")] = 30,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the full result (per-run numbers) as JSON.")] = None,
    markdown: Annotated[Path | None, typer.Option(help="Also write the table as Markdown.")] = None,
    trust_checkpoint: Annotated[bool, typer.Option("--trust-checkpoint", help="Allow unpickling a torch.save'd module.")] = False,
    vecnormalize: Annotated[Path | None, typer.Option(help="stable-baselines3 VecNormalize.save() file.")] = None,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """PW-Net against the paper's baselines (PW-Net*, k-means, VIPER, random prototypes): reward and fidelity."""
    import json

    from pwconvert.baselines.compare import compare as run_compare
    from pwconvert.baselines.compare import markdown_table

    _not_swapped("compare", agent, manifest)
    chosen = [m.strip() for m in methods.split(",") if m.strip()]
    result = _run(lambda: run_compare(agent, manifest, chosen, runs, episodes, trust_checkpoint, vecnormalize, show_progress=_show_progress(progress)))
    table = Table(title=f"{result['env']}: {runs} runs x {episodes} episodes")
    for column in ("method", "reward (mean ± SE over runs)", "accuracy (%)" if result["metric"] == "accuracy" else "MSE"):
        table.add_column(column, justify="left" if column == "method" else "right")
    for line in markdown_table(result).splitlines()[2:]:
        table.add_row(*[cell.strip() for cell in line.strip("|").split("|")])
    out.print(table)
    if json_out is not None:
        json_out.write_text(json.dumps(result, indent=2) + "\n")
    if markdown is not None:
        markdown.write_text(markdown_table(result))


@app.command(cls=Command)
def init(
    agent: Annotated[Path, typer.Argument(help="The trained agent checkpoint.")],
    env: Annotated[str, typer.Option(help="Gymnasium id the agent acts in.")],
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Write the manifest here instead of printing it.")] = None,
    trust_checkpoint: Annotated[bool, typer.Option("--trust-checkpoint", help="Allow unpickling a torch.save'd module.")] = False,
    factory: Annotated[str | None, typer.Option(help="For a state dict: 'package.module:function' that builds the module (looked up beside -o's file, else here).")] = None,
    factory_kwargs: Annotated[str | None, typer.Option(help="The factory's keyword arguments as a JSON object, e.g. '{\"h\": 84, \"w\": 84}'.")] = None,
    agent_output: Annotated[int | None, typer.Option("--output-index", min=0, help="For a forward returning a tuple: the element the action comes from (agent.output).")] = None,
    propose: Annotated[int, typer.Option("--propose", min=0, metavar="K", help="Collect data and propose K pinned candidate states per action, drawn in a candidate sheet (-o's name with .candidates.png, else candidates.png).")] = 0,
    vecnormalize: Annotated[Path | None, typer.Option(help="stable-baselines3 VecNormalize.save() file the agent was trained with (pass it to wrap too).")] = None,
    q_values: Annotated[bool | None, typer.Option("--q-values/--no-q-values", help="The agent's outputs are action values (a custom Q-network; SB3 DQN and QR-DQN zips say so themselves): writes agent.q_values.")] = None,
) -> None:
    """Write a starter manifest: actions named from the environment, prototypes per action (or +/- per dimension)."""
    from pwconvert.manifest.starter import starter_manifest

    kwargs = _json_object(factory_kwargs, "--factory-kwargs")
    base_dir = output.resolve().parent if output is not None else None
    sheet = output.with_suffix(".candidates.png") if output is not None else Path("candidates.png")
    text = _run(lambda: starter_manifest(agent, env, trust_checkpoint, factory=factory, factory_kwargs=kwargs, base_dir=base_dir, output=agent_output,
                                         propose=propose, sheet=sheet, vecnormalize=vecnormalize, q_values=q_values))
    if output is None:
        sys.stdout.write(text)  # verbatim: a console would wrap long lines
        return
    output.write_text(text)
    drawn = f" and the candidate sheet {sheet}" if propose else ""
    statistics = f" --vecnormalize {vecnormalize}" if vecnormalize is not None else ""
    err.print(f"wrote {output}{drawn}; edit the names, then run: pwconvert wrap {agent} {output}{statistics}", highlight=False)


def _json_object(text: str | None, option: str) -> dict[str, Any] | None:
    """A JSON object given on the command line, or a bad-input error naming the option."""
    import json

    from pwconvert.errors import ManifestError

    if text is None:
        return None
    try:
        value = json.loads(text)
    except ValueError as exc:
        _fail(ManifestError(f"{option}: not valid JSON ({exc}); give an object such as '{{\"h\": 84, \"w\": 84}}'."))
    if not isinstance(value, dict):
        _fail(ManifestError(f"{option}: a JSON object (keyword arguments) is needed, not a {type(value).__name__}."))
    return value


@app.command(cls=Command)
def explain(
    bundle: Annotated[Path, typer.Argument(help="A NAME.pwnet directory.")],
    obs: Annotated[Path | None, typer.Argument(help="One observation saved with numpy.save (.npy).")] = None,
    episode: Annotated[bool, typer.Option("--episode", help="Run one episode in the bundle's environment and write a replay: MP4, or GIF for a .gif name.")] = False,
    seed: Annotated[int, typer.Option(help="--episode: the episode's reset seed.")] = 0,
    max_steps: Annotated[int | None, typer.Option(min=1, help="--episode: stop after this many steps.")] = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Picture to write (default explanation.png; with --episode, episode.mp4, or a .gif name).")] = None,
    progress: Annotated[bool, typer.Option(help="--episode: show the steps and the encoding as they go.")] = True,
) -> None:
    """Why the bundle acts as it does: a table and a picture for one state, or a replay of an episode (MP4 or GIF)."""
    from pwconvert.errors import BundleError
    from pwconvert.explain.local import explain_state, replay_episode

    if episode == (obs is not None):
        _fail(BundleError("give either an observation file or --episode (not both, not neither)."))
    if episode:
        show = _show_progress(progress)
        replay = _run(lambda: replay_episode(bundle, output or Path("episode.mp4"), seed=seed, max_steps=max_steps, show_progress=show))
        flagged = f", {100 * replay.unfamiliar_rate:.1f}% of the states unfamiliar" if replay.unfamiliar_rate is not None else ""
        out.print(f"episode (seed {seed}): {replay.steps} steps, return {replay.episode_return:.2f}{flagged}; wrote {replay.path}", highlight=False)
        return
    target = output or Path("explanation.png")
    why = _run(lambda: explain_state(bundle, obs, target))
    table = Table(title=f"action: {why.action_name}", show_header=True, header_style="bold")
    for column in ("prototype", "action", "W'", "similarity", "contribution W'·sim"):
        table.add_column(column, justify="left" if column in ("prototype", "action") else "right")
    deciding = {p.index for p in why.deciding}
    for proto in why.prototypes:
        mark = " ◀ decided" if proto.index in deciding else ""
        table.add_row(proto.name + mark, proto.action_name, f"{proto.weight:+g}", f"{why.similarities[proto.index]:.4f}", f"{why.contributions[proto.index]:+.4f}")
    out.print(table)
    out.print(f"most similar prototype: {why.most_similar.name} (similarity {why.similarities[why.most_similar.index]:.4f})", highlight=False)
    if why.unfamiliar is not None:
        verdict = "UNFAMILIAR: unlike the states the agent was trained on" if why.unfamiliar else "familiar"
        out.print(f"familiarity {why.familiarity:.3f}: {verdict}", style="bold red" if why.unfamiliar else None, highlight=False)
    out.print(f"wrote {target}", highlight=False)


@app.command(cls=Command)
def inspect(
    agent: Annotated[Path, typer.Argument(help="The trained agent checkpoint.")],
    env: Annotated[str | None, typer.Option(help="Gymnasium id the agent acts in: gives the spaces and checks the split on real states.")] = None,
    head: Annotated[str | None, typer.Option(help="Name of the final linear layer, if not detected.")] = None,
    latent: Annotated[str | None, typer.Option(help="The layer whose output is the latent (agent.latent).")] = None,
    output: Annotated[int | None, typer.Option("--output-index", min=0, help="For a forward returning a tuple: the element the action comes from (agent.output).")] = None,
    factory: Annotated[str | None, typer.Option(help="For a state dict: 'package.module:function' that builds the module.")] = None,
    trust_checkpoint: Annotated[bool, typer.Option("--trust-checkpoint", help="Allow unpickling a torch.save'd module.")] = False,
    manifest: Annotated[Path | None, typer.Option(help="Take the agent keys (format, head, latent, output, factory, factory_kwargs, batchnorm) and the env from this manifest.")] = None,
    vecnormalize: Annotated[Path | None, typer.Option(help="stable-baselines3 VecNormalize.save() file the agent was trained with.")] = None,
) -> None:
    """Show what pwconvert sees in a checkpoint: format, linear layers, latent candidates, the split, spaces."""
    from pwconvert.agents.inspection import inspect_agent

    info = _run(lambda: inspect_agent(agent, env, head, trust_checkpoint, factory, latent, manifest, output, vecnormalize))
    table = Table(title=f"pwconvert inspect {agent}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    for key, value in info.items():
        table.add_row(key, str(value))
    out.print(table)
