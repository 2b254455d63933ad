"""Train the PW-Net heads to imitate the black box, on cached latents only (the encoder is frozen).

Loss as in the paper: cross-entropy against the black box's action for discrete action spaces, MSE against
its action for continuous ones. Value-based agents (DQN family) are distilled instead: the heads learn the softmax
of the agent's action values at a temperature set by their typical margin, so a state where two actions are worth
almost the same teaches "either, this one slightly", not a certainty the agent does not have (hard labels there
make the heads memorise near-ties, which generalises worse). Data is split by episode, so the held-out fidelity is
measured on whole episodes the heads never saw; a validation split decides when to stop and picks the best epoch.
Minibatch Adam leaves the heads short of the training loss's minimum (its own noise), so a short L-BFGS polish on
the states they fit worst follows, kept as far as it lowers the loss on all training states.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from pwconvert.manifest import TrainingConfig
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.model import PWNet
from pwconvert.progress import Progress

CHUNK_ELEMENTS = 2_097_152  # 2**21
"""Rows x P x D per pass over many states (evaluation, the polish's loss and gradient): the heads' (P, rows, D)
activations then stay small, so memory does not grow with the data or the prototypes, and a pass over many rows is
faster in such chunks than in one (benchmarks/bench_passes.py)."""
MIN_EPISODES_FOR_EPISODE_SPLIT = 5
_BLOCKS = 10


@dataclass(frozen=True)
class Splits:
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    unit: str
    """'episode', or 'block' (contiguous tenths of the data) when there are too few episodes."""


def split_rows(episode: np.ndarray, holdout: float, validation: float, seed: int) -> Splits:
    """Row indices of the train, validation and held-out test sets, by whole episodes."""
    episodes = np.unique(episode)
    if len(episodes) >= MIN_EPISODES_FOR_EPISODE_SPLIT:
        unit, groups = "episode", [np.flatnonzero(episode == e) for e in episodes]
    else:
        unit, groups = "block", np.array_split(np.arange(len(episode)), _BLOCKS)
    order = np.random.default_rng(seed).permutation(len(groups))
    n_test = max(1, int(round(holdout * len(groups))))
    n_val = int(round(validation * len(groups)))
    if validation > 0 and n_val == 0 and len(groups) - n_test >= 3:
        n_val = 1
    pick = lambda ids: np.sort(np.concatenate([groups[i] for i in ids])) if len(ids) else np.zeros(0, np.int64)  # noqa: E731
    return Splits(
        train=pick(order[n_test + n_val :]), val=pick(order[n_test : n_test + n_val]), test=pick(order[:n_test]), unit=unit
    )


@dataclass
class TrainResult:
    model: PWNet
    metric: str
    """'accuracy' (discrete) or 'mse' (continuous), against the black box's action."""
    fidelity: dict[str, float]
    """The metric on each split: train, val (when used) and test (held out)."""
    best_epoch: int
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0
    steps: int = 0
    """Optimizer steps taken."""
    stopped: str = ""
    """Why training stopped: 'epochs', 'patience', 'max_steps' or 'max_seconds'."""
    temperature: float | None = None
    """The softmax temperature of the action values learned (value-based agents), in their units; None: hard labels."""
    polish: dict[str, float | int | bool] | None = None
    """The L-BFGS polish after the epochs (`polish`): rows, iterations kept and tried, training loss before and after
    (of the heads kept), kept (any iteration kept); None: off."""


def value_targets(values: np.ndarray, rows: np.ndarray, fraction: float) -> tuple[torch.Tensor, float] | None:
    """(softmax(values / tau) for every state, tau): tau is `fraction` of the median gap between the best two action
    values on `rows` (the training states), so the targets do not depend on the values' scale. None where that gap
    is not positive (values that are all tied, or one column per action is missing): hard labels then."""
    if fraction <= 0 or values.ndim != 2 or values.shape[1] < 2 or len(rows) == 0:
        return None
    top = np.sort(values[rows].astype(np.float64), axis=1)[:, -2:]
    tau = fraction * float(np.median(top[:, 1] - top[:, 0]))
    if not (math.isfinite(tau) and tau > 0):
        return None
    return torch.softmax(torch.as_tensor(values, dtype=torch.float64) / tau, dim=1).float(), tau


def row_chunks(model: PWNet, rows: int) -> tuple[torch.Tensor, ...]:
    """Indices 0..rows-1 in chunks of `CHUNK_ELEMENTS` // (P * D) rows."""
    count, _, size = model.heads.w1.shape
    return torch.arange(rows).split(max(1, CHUNK_ELEMENTS // (count * size)))


def fidelity(model: PWNet, z: torch.Tensor, targets: torch.Tensor, actions: ActionMap, learned: torch.Tensor | None = None) -> tuple[float, float]:
    """(accuracy, or MSE in the env's action units, against the black box; training loss) on a split, in chunks.

    `learned`: the split's value targets (`value_targets`) where the heads learn those: the loss is theirs."""
    hits, sq_err, loss, n = 0.0, 0.0, 0.0, len(z)
    if n == 0:
        return float("nan"), float("nan")
    discrete = actions.space.discrete
    if not discrete:
        low, high = torch.as_tensor(actions.space.low), torch.as_tensor(actions.space.high)
        offset, scale = torch.as_tensor(actions.offset), torch.as_tensor(actions.scale)
    with torch.no_grad():
        for rows in row_chunks(model, n):
            values, _ = model(z[rows])
            target = targets[rows]
            goal = target if learned is None else learned[rows]
            loss += float(_loss(model, values, goal, discrete)) * len(target)
            if discrete:
                hits += float((values.argmax(dim=-1) == target).sum())
            else:
                ours = torch.minimum(torch.maximum(offset + scale * model.activate(values), low), high)
                sq_err += float((ours - (offset + scale * target)).pow(2).mean(dim=1).sum())
    return (hits / n if discrete else sq_err / n), loss / n


def _loss(model: PWNet, values: torch.Tensor, target: torch.Tensor, discrete: bool, per_row: bool = False) -> torch.Tensor:
    """`target`: actions (class indices, or continuous actions), or value targets (one probability per action).
    `per_row`: each row's term instead of their mean."""
    if discrete:
        return F.cross_entropy(values, target, reduction="none" if per_row else "mean")
    if per_row:
        return F.mse_loss(model.activate(values), target, reduction="none").mean(dim=1)
    return F.mse_loss(model.activate(values), target)


def _row_losses(model: PWNet, z: torch.Tensor, target: torch.Tensor, features: torch.Tensor | None, discrete: bool) -> torch.Tensor:
    """Each row's term of `_loss`, in chunks, without gradients."""
    with torch.no_grad():
        return torch.cat([_loss(model, model(z[rows], features)[0], target[rows], discrete, per_row=True)
                          for rows in row_chunks(model, len(z))])


def _backward_mean_loss(model: PWNet, z: torch.Tensor, target: torch.Tensor, features: torch.Tensor | None, discrete: bool) -> torch.Tensor:
    """`_loss` on all of `z`, its gradient added to the heads' `.grad`, one `row_chunks` chunk at a time: the same
    mean and gradient as one pass, without one pass's memory."""
    total = torch.zeros(())
    for rows in row_chunks(model, len(z)):
        loss = _loss(model, model(z[rows], features)[0], target[rows], discrete) * (len(rows) / len(z))
        loss.backward()
        total += loss.detach()
    return total


POLISH_SHARE = 0.3
"""The share of training states, those fitted worst, that the L-BFGS polish works on: the others are fitted already,
and leaving them out makes each iteration this much cheaper."""
POLISH_CHUNK = 10
"""L-BFGS iterations between two checks of the loss on all training states: a polish that starts to fit the worst
states at the others' expense is stopped, and its last chunk undone, before it spends the rest of its budget."""


def _polish(model: PWNet, z_fit: torch.Tensor, learned: torch.Tensor, features: torch.Tensor | None, discrete: bool, iterations: int,
            deadline: float | None = None) -> dict:
    """L-BFGS on the training rows the heads fit worst, in chunks of `POLISH_CHUNK` iterations; each chunk is kept only
    if the loss on every training row fell, and the first that does not lower it is undone and ends the polish. No
    chunk starts after `deadline` (a `time.perf_counter()` value: the fit's `max_seconds`).

    "Worst" is the loss above the least it can be: for value targets, the cross-entropy less the target's own
    entropy (the KL divergence), since a near-even row's cross-entropy never reaches zero."""
    losses = _row_losses(model, z_fit, learned, features, discrete)
    before = float(losses.mean())
    excess = losses + torch.special.xlogy(learned, learned).sum(dim=1) if discrete and learned.ndim == 2 else losses
    worst = excess.topk(min(len(z_fit), max(1, math.ceil(POLISH_SHARE * len(z_fit))))).indices
    z_worst, goal = z_fit[worst], learned[worst]
    optimizer = torch.optim.LBFGS(model.heads.parameters(), lr=1.0, max_iter=POLISH_CHUNK, history_size=20, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optimizer.zero_grad(set_to_none=True)
        return _backward_mean_loss(model, z_worst, goal, features, discrete)

    best, kept, tried = before, 0, 0
    while tried < iterations:
        saved = copy.deepcopy(model.heads.state_dict())
        chunk = min(POLISH_CHUNK, iterations - tried)
        optimizer.param_groups[0].update(max_iter=chunk, max_eval=chunk * 5 // 4)
        optimizer.step(closure)
        tried = int(optimizer.state_dict()["state"][0]["n_iter"])
        after = float(_row_losses(model, z_fit, learned, features, discrete).mean())
        if not (math.isfinite(after) and after < best):
            model.heads.load_state_dict(saved)
            break
        best, kept = after, tried
        if deadline is not None and time.perf_counter() >= deadline:
            break
    return {"rows": len(worst), "iterations": kept, "tried": tried, "train_loss_before": before, "train_loss_after": best,
            "kept": kept > 0}


def _better(metric: str, score: tuple[float, float], best: tuple[float, float] | None) -> bool:
    """(metric, loss) against the best so far: the metric decides, the loss breaks ties (accuracy saturates)."""
    if best is None:
        return True
    if score[0] != best[0]:
        return score[0] > best[0] if metric == "accuracy" else score[0] < best[0]
    return score[1] < best[1]


IMPROVEMENT = 1e-3
"""A validation loss counts as improved when it falls below the best so far by this fraction."""


def _nonzero_features(z_train: torch.Tensor, prototype_latents: torch.Tensor) -> torch.Tensor | None:
    """The latent features that are not zero on every training state and prototype; None when that is all of them.

    The others' first-layer weights get an exact zero gradient, so Adam leaves them as they are and training on
    the nonzero features alone is the same computation with fewer multiply-adds (PWNet.similarities)."""
    nonzero = (z_train != 0).any(dim=0) | (prototype_latents != 0).any(dim=0)
    return None if bool(nonzero.all()) else nonzero.nonzero().squeeze(1)


@contextlib.contextmanager
def _threads(count: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_pwnet(
    prototype_latents: np.ndarray,
    weights: np.ndarray,
    activations: tuple[str, ...],
    latents: np.ndarray,
    targets: np.ndarray,
    splits: Splits,
    config: TrainingConfig,
    actions: ActionMap,
    show_progress: bool = False,
    start: PWNet | None = None,
    agent_values: np.ndarray | None = None,
) -> TrainResult:
    """Train the heads with Adam and exponential learning-rate decay until validation stops improving.

    `targets` are the black box's actions as the wrapper learns them (`ActionMap.normalized`). The stopping rule
    follows the data: after each epoch the validation loss is measured, and training ends when it has not improved
    for `patience` epochs (or after `epochs`, when fixed), within `max_steps` (and `max_seconds`, when set). The
    epoch best on validation is kept, then polished (`_polish`) while the time budget lasts. `start` continues
    from trained heads (DAgger rounds). `agent_values`: the black box's action values per state, for a value-based
    agent: the heads then learn them (`value_targets`, at `value_temperature`), and accuracy is still measured
    against the agent's action.
    """
    with _threads(config.threads):
        started = time.perf_counter()
        torch.manual_seed(config.seed)
        generator = torch.Generator().manual_seed(config.seed)
        model = PWNet(torch.as_tensor(prototype_latents), torch.as_tensor(weights), activations, config.prototype_size, config.eps)
        if start is not None:
            model.heads.load_state_dict(start.heads.state_dict())
        optimizer = torch.optim.Adam(model.heads.parameters(), lr=config.lr, fused=True)  # one kernel for all parameters
        schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=config.lr_decay)
        z = torch.as_tensor(latents, dtype=torch.float32)
        y = torch.as_tensor(targets)
        z_train, y_train = z[splits.train], y[splits.train]
        features = _nonzero_features(z_train, model.prototype_latents)
        z_fit = z_train if features is None else z_train[:, features]
        z_val, y_val = z[splits.val], y[splits.val]
        discrete = actions.space.discrete
        metric = "accuracy" if discrete else "mse"
        distilled = value_targets(agent_values, splits.train, config.value_temperature) if discrete and agent_values is not None else None
        learned, temperature = distilled if distilled is not None else (y, None)
        learned_train, learned_val = learned[splits.train], (None if temperature is None else learned[splits.val])
        history: list[dict[str, float]] = []
        best_score, best_epoch, best_state = None, 0, None
        best_loss, since, steps, stopped, epoch = math.inf, 0, 0, "", 0
        total_epochs = config.epochs or max(1, -(-config.max_steps // max(1, -(-len(z_train) // config.batch_size))))
        with Progress("training", total=total_epochs, enabled=show_progress) as bar:
            while not stopped:
                epoch += 1
                model.train()
                epoch_started = time.perf_counter()
                order = torch.randperm(len(z_train), generator=generator)
                total = 0.0
                for batch in order.split(config.batch_size):
                    values, _ = model(z_fit[batch], features)
                    loss = _loss(model, values, learned_train[batch], discrete)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    total += loss.item() * len(batch)
                    steps += 1
                    if steps >= config.max_steps:
                        break
                schedule.step()
                model.eval()
                entry = {"epoch": epoch, "train_loss": total / max(1, len(z_train)), "seconds": time.perf_counter() - epoch_started}
                status = f"loss {entry['train_loss']:.4f}"
                watched = entry["train_loss"]
                if len(z_val):
                    entry["val_" + metric], entry["val_loss"] = fidelity(model, z_val, y_val, actions, learned_val)
                    status += f"  val {metric} {entry['val_' + metric]:.4f}"
                    watched = entry["val_loss"]
                    if _better(metric, (entry["val_" + metric], entry["val_loss"]), best_score):
                        best_score, best_epoch = (entry["val_" + metric], entry["val_loss"]), epoch
                        best_state = copy.deepcopy(model.heads.state_dict())
                since = 0 if watched < best_loss * (1 - IMPROVEMENT) else since + 1
                best_loss = min(best_loss, watched)
                history.append(entry)
                bar.advance(1, status=status)
                if config.epochs is not None:
                    stopped = "epochs" if epoch >= config.epochs else ""
                elif since >= config.patience:
                    stopped = "patience"
                if steps >= config.max_steps:
                    stopped = "max_steps"
                elif config.max_seconds is not None and time.perf_counter() - started >= config.max_seconds:
                    stopped = "max_seconds"
        if best_state is not None:
            model.heads.load_state_dict(best_state)
        else:
            best_epoch = epoch
        polished = None
        if config.polish and stopped != "max_seconds" and len(z_train):
            deadline = None if config.max_seconds is None else started + config.max_seconds
            polished = _polish(model, z_fit, learned_train, features, discrete, config.polish, deadline)
        model.eval()
        model.cache_prototypes()
        scores = {"train": fidelity(model, z_train, y_train, actions)[0], "test": fidelity(model, z[splits.test], y[splits.test], actions)[0]}
        if len(z_val):
            scores["val"] = fidelity(model, z_val, y_val, actions)[0]
        return TrainResult(model, metric, scores, best_epoch, history, time.perf_counter() - started, steps, stopped, temperature, polished)
