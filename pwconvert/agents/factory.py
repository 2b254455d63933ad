"""`agent.factory`: build a state dict's module with the user's own code, imported beside the manifest first.

The factory, its kwargs, its source file and that file's sha256 are recorded in the bundle, so `evaluate --agent` and
`validate --agent` rebuild the same module from anywhere and refuse one whose source changed.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec
from pwconvert.runtime.integrity import sha256_file


def last_line(exc: BaseException) -> str:
    """The informative line of an exception; TorchScript errors carry a long serialized traceback first."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def _beside(base_dir: Path | None, module_name: str) -> Path | None:
    """The file `module_name` would be imported from in `base_dir` (a module file or a package), if there is one."""
    if base_dir is None:
        return None
    stem = Path(base_dir, *module_name.split("."))
    for candidate in (stem.with_suffix(".py"), stem / "__init__.py"):
        if candidate.is_file():
            return candidate.resolve()
    return None


def _import_factory_module(module_name: str, base_dir: Path | None, where: str) -> Any:
    """Import the factory's module, searched first in `base_dir` (the manifest's directory).

    A module of the same name imported earlier from elsewhere is dropped first, so the one beside the manifest is
    used. A module that is found but imports something missing is reported as such, naming the missing dependency.
    """
    beside = _beside(base_dir, module_name)
    cached = sys.modules.get(module_name)
    if beside is not None and cached is not None and Path(getattr(cached, "__file__", "") or "").resolve() != beside:
        for name in [n for n in sys.modules if n == module_name or n.startswith(module_name + ".")]:
            del sys.modules[name]
    with on_sys_path([str(base_dir)] if base_dir is not None else []):
        importlib.invalidate_caches()
        try:
            return importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            missing = exc.name or ""
            if missing == module_name or module_name.startswith(missing + ".") or not missing:
                searched = f"beside the manifest ({base_dir})" if base_dir is not None else "in the current directory"
                raise AgentError(f"{where}: module '{missing or module_name}' not found {searched} or on PYTHONPATH. Fix the name or add its folder to PYTHONPATH.") from exc
            found = beside or _origin(module_name)
            at = f" ({found})" if found else ""
            raise AgentError(
                f"{where}: the module '{module_name}' was found{at}, but importing it failed because it imports "
                f"'{missing}', which is not installed here. Install it (pip install {missing.split('.')[0]}, or the package "
                f"that provides it), or remove that import from {found.name if found else module_name}."
            ) from exc
        except Exception as exc:  # noqa: BLE001 - user code: SyntaxError, ImportError, anything at import time
            raise AgentError(f"{where}: importing the module '{module_name}' failed: {type(exc).__name__}: {last_line(exc)}.") from exc


@contextlib.contextmanager
def on_sys_path(folders: list[str]) -> Iterator[None]:
    """`folders` first on sys.path for the block (user code beside a manifest or checkpoint); what was imported from
    them stays imported."""
    added = [f for f in folders if f not in sys.path]
    sys.path[:0] = added
    try:
        yield
    finally:
        for folder in added:
            sys.path.remove(folder)


def _import_root(source: Path | None, module_name: str) -> str | None:
    """The directory that, on sys.path, makes `module_name` import from `source` (`a/b.py` for `a.b` -> the folder holding a)."""
    if source is None:
        return None
    root = source.parent
    for _ in range(len(module_name.split(".")) - 1 + (source.name == "__init__.py")):
        root = root.parent
    return str(root)


def _origin(module_name: str) -> Path | None:
    try:
        found = importlib.util.find_spec(module_name)
    except (ImportError, ValueError):
        return None
    return Path(found.origin) if found is not None and found.origin and Path(found.origin).is_file() else None


def build_with_factory(spec: AgentSpec, record: dict[str, Any] | None = None) -> torch.nn.Module:
    """Call `package.module:function(**agent.factory_kwargs)` (searched first beside the manifest) to build the module.

    `record`, when given, receives the factory's name, kwargs, source file, its directory and its sha256; with
    `spec.expected_factory_sha256` (a bundle's recorded factory) a changed source file is refused.
    """
    module_name, _, attribute = (spec.factory or "").partition(":")
    where = f"agent.factory '{spec.factory}'"
    imported = _import_factory_module(module_name, spec.base_dir, where)
    factory: Callable[..., Any] | None = getattr(imported, attribute, None)
    if factory is None:
        raise AgentError(f"{where}: module '{module_name}' has no '{attribute}'. Name a function that returns the agent's nn.Module.")
    source = Path(imported.__file__).resolve() if getattr(imported, "__file__", None) else None
    digest = sha256_file(source) if source is not None and source.is_file() else None
    if spec.expected_factory_sha256 is not None and digest != spec.expected_factory_sha256:
        raise AgentError(
            f"{where}: its source file {source} has changed since the bundle was made (sha256 {str(digest)[:12]}..., the "
            f"bundle recorded {spec.expected_factory_sha256[:12]}...): the module it builds may not be the agent that "
            "was wrapped. Restore that file, or wrap the agent again."
        )
    kwargs = dict(spec.factory_kwargs or {})
    try:
        module = factory(**kwargs)
    except Exception as exc:  # noqa: BLE001 - user code
        called = f"with {json.dumps(kwargs, default=str)} (agent.factory_kwargs)" if kwargs else "without arguments"
        hint = "" if kwargs or not isinstance(exc, TypeError) else " If it takes arguments, give them in agent.factory_kwargs: {name: value, ...}."
        raise AgentError(f"{where} failed when called {called}: {last_line(exc)}.{hint}") from exc
    if not isinstance(module, torch.nn.Module):
        raise AgentError(f"{where} returned a {type(module).__name__}, not an nn.Module.")
    if record is not None:
        record.update(name=spec.factory, kwargs=kwargs, file=str(source) if source else None, sha256=digest, dir=_import_root(source, module_name))
    return module
