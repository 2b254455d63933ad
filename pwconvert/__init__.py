"""pwconvert: wrap a trained RL agent in a Prototype-Wrapper Network and export an interpretable ONNX bundle.

The public API, one name per stage a program calls (the CLI calls the same functions):

    from pwconvert import wrap, validate_bundle, evaluate_bundle, Bundle
    result = wrap("agent.pt", "manifest.yaml", "out/")       # -> WrapResult; raises PWConvertError, writes nothing
    report = validate_bundle(result.bundle)                  # -> Report (report.passed, report.text())
    bundle = Bundle.load(result.bundle)                      # the app runtime: numpy and onnxruntime only
    action = bundle.act(obs); why = bundle.explain(obs)

Names are imported on first use, so `import pwconvert` (and `pwconvert.runtime`) stays light: an app that uses only
`Bundle` never loads torch. docs/ARCHITECTURE.md walks through the modules.
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any


def _installed_version() -> str:
    """The version of whichever distribution holds this package: the whole tool, or `pwconvert-runtime`."""
    for distribution in ("pwconvert", "pwconvert-runtime"):
        try:
            return version(distribution)
        except PackageNotFoundError:
            continue
    return "0.0.0+unknown"  # running from a source tree that was never installed


__version__ = _installed_version()

BUNDLE_FORMAT_VERSION = 1
MANIFEST_FORMAT_VERSION = 1

_PUBLIC = {
    "wrap": "pwconvert.pipeline.wrap",
    "WrapResult": "pwconvert.pipeline.wrap",
    "validate_bundle": "pwconvert.pipeline.validate",
    "evaluate_bundle": "pwconvert.pipeline.evaluate",
    "compare": "pwconvert.baselines.compare",
    "load_manifest": "pwconvert.manifest",
    "load_black_box": "pwconvert.agents",
    "Bundle": "pwconvert.runtime",
    "Explanation": "pwconvert.runtime",
    "PWConvertError": "pwconvert.errors",
}
__all__ = ["BUNDLE_FORMAT_VERSION", "MANIFEST_FORMAT_VERSION", "__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    if name not in _PUBLIC:
        raise AttributeError(f"module 'pwconvert' has no attribute '{name}'")
    try:
        module = import_module(_PUBLIC[name])
    except ModuleNotFoundError as exc:
        if not (exc.name or "").startswith("pwconvert."):
            raise
        raise ModuleNotFoundError(
            f"pwconvert.{name} is part of the converter, which this environment lacks (it has pwconvert-runtime: Bundle and "
            "Explanation only). Install the whole tool with `pip install pwconvert` to wrap, validate or evaluate bundles.",
            name=exc.name,
        ) from exc
    return getattr(module, name)
