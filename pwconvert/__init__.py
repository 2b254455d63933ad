"""pwconvert: wrap a trained RL agent in a Prototype-Wrapper Network and export an interpretable ONNX bundle.

Kept import-light on purpose: `pwconvert.runtime` must load with numpy and onnxruntime alone.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("pwconvert")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

BUNDLE_FORMAT_VERSION = 1
MANIFEST_FORMAT_VERSION = 1

