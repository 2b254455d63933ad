"""The public API: every name in pwconvert.__all__ resolves, and the runtime's names load without torch."""

from __future__ import annotations

import subprocess
import sys

import pwconvert


def test_every_public_name_resolves() -> None:
    for name in pwconvert.__all__:
        assert getattr(pwconvert, name) is not None, name


def test_the_runtime_through_the_top_level_never_imports_torch() -> None:
    code = "import sys, pwconvert; pwconvert.Bundle; pwconvert.Explanation; print('torch' in sys.modules, 'onnxruntime' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["False", "True"]


def test_python_m_pwconvert_is_the_cli() -> None:
    result = subprocess.run([sys.executable, "-m", "pwconvert", "--version"], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == f"pwconvert {pwconvert.__version__}"
