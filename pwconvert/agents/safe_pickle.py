"""Read the numbers out of a pickle without running any of it (for SB3's VecNormalize statistics).

`VecNormalize.save` pickles the whole wrapper object. This unpickler builds numpy arrays and dtypes with
numpy's own reconstruction functions, and turns every other global the pickle names (its classes, and any
function a malicious pickle might call) into an inert record that only stores its arguments and state.
"""

from __future__ import annotations

import collections
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.errors import AgentError


def _numpy_builders() -> dict[tuple[str, str], Any]:
    multiarray = np._core.multiarray if hasattr(np, "_core") else np.core.multiarray
    numeric = np._core.numeric if hasattr(np, "_core") else np.core.numeric
    builders: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for package in ("numpy.core", "numpy._core"):
        builders[(f"{package}.multiarray", "_reconstruct")] = multiarray._reconstruct
        builders[(f"{package}.multiarray", "scalar")] = multiarray.scalar
        builders[(f"{package}.numeric", "_frombuffer")] = numeric._frombuffer
    builders[("collections", "OrderedDict")] = collections.OrderedDict
    return builders


class Inert:
    """Stands in for any class or function named in the pickle: records, never executes."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs, self.state = args, kwargs, None

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _InertUnpickler(pickle.Unpickler):
    _allowed = _numpy_builders()

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._allowed:
            return self._allowed[(module, name)]
        return type(name, (Inert,), {"pickled_module": module})


def inert_load(path: Path) -> Any:
    with open(path, "rb") as handle:
        return _InertUnpickler(handle).load()


def _fields(obj: Any) -> dict[str, Any]:
    state = obj.state if isinstance(obj, Inert) else None
    if isinstance(state, tuple) and state and isinstance(state[-1], dict):  # (dict_state, slot_state) forms
        state = state[0] if isinstance(state[0], dict) else state[-1]
    return state if isinstance(state, dict) else {}


def load_vecnormalize(path: Path, obs_shape: tuple[int, ...]) -> dict[str, Any] | None:
    """mean, var, epsilon and clip_obs of a `VecNormalize.save` file, checked against the observation shape (None:
    it normalised rewards only, norm_obs=False, so the policy saw the environment's own observations)."""
    if not Path(path).is_file():
        raise AgentError(f"--vecnormalize {path}: file not found. Pass the file written by VecNormalize.save().")
    try:
        wrapper = _fields(inert_load(Path(path)))
    except Exception as exc:  # noqa: BLE001 - any malformed pickle
        raise AgentError(f"--vecnormalize {path}: not a readable VecNormalize file ({exc}).") from exc
    if not wrapper.get("norm_obs", True):
        return None
    stats = _fields(wrapper.get("obs_rms"))
    mean, var = stats.get("mean"), stats.get("var")
    if not isinstance(mean, np.ndarray) or not isinstance(var, np.ndarray):
        raise AgentError(f"--vecnormalize {path}: no observation statistics (obs_rms.mean, obs_rms.var) found; is it a VecNormalize.save() file?")
    if mean.shape != tuple(obs_shape):
        raise AgentError(f"--vecnormalize {path}: statistics have shape {mean.shape}, the observations {tuple(obs_shape)}.")
    return {
        "mean": mean.astype(np.float64),
        "var": var.astype(np.float64),
        "epsilon": float(wrapper.get("epsilon", 1e-8)),
        "clip_obs": float(wrapper.get("clip_obs", 10.0)),
    }
