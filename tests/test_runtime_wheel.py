"""The runtime-only install: the `pwconvert-runtime` wheel (packaging/runtime_wheel.py) in a clean virtual
environment runs a bundle with numpy and onnxruntime alone; torch and the rest of the converter are not there.

No package index here: the wheel goes in with --no-deps, and numpy and onnxruntime are this interpreter's own
copies, linked into a folder of their own (.ci/run installs the wheel with its dependencies from the index).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import venv
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest
from conftest import ROOT

CHECK = ROOT / ".ci" / "check_runtime_wheel.py"


def _build_wheel(out: Path) -> Path:
    spec = importlib.util.spec_from_file_location("runtime_wheel", ROOT / "packaging" / "runtime_wheel.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.build(out, isolated=False)


def _only(names: tuple[str, ...], folder: Path) -> Path:
    """A folder holding links to these packages of this interpreter (and their bundled libraries), nothing else."""
    folder.mkdir()
    for name in names:
        package = Path(importlib.util.find_spec(name).origin).parent
        for path in package.parent.glob(f"{name}*"):  # numpy, numpy.libs, numpy-2.x.dist-info, ...
            (folder / path.name).symlink_to(path)
    return folder


@pytest.mark.slow  # .ci/run installs the same wheel from the index in a clean venv and runs a bundle with it
def test_the_runtime_wheel_runs_a_bundle_without_the_converter(example_wrap, tmp_path: Path) -> None:
    wheel = _build_wheel(tmp_path / "dist")
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {n for n in names if not n.split("/")[0].endswith(".dist-info")}
    runtime = {f"pwconvert/runtime/{p.name}" for p in (ROOT / "pwconvert" / "runtime").glob("*.py")}  # the whole runtime package
    assert modules == {"pwconvert/__init__.py", "pwconvert/errors.py", "pwconvert/spaces.py", *runtime}
    metadata_name = next(n for n in names if n.endswith(".dist-info/METADATA"))
    metadata = Parser().parsestr(zipfile.ZipFile(wheel).read(metadata_name).decode())
    assert metadata["Name"] == "pwconvert-runtime"
    assert sorted(r.split(">")[0] for r in metadata.get_all("Requires-Dist")) == ["numpy", "onnxruntime"]

    env = tmp_path / "venv"
    venv.create(env, with_pip=False)
    python = env / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True)
    site = next((env / "lib").glob("python*/site-packages"))
    (site / "runtime-deps.pth").write_text(f"{_only(('numpy', 'onnxruntime'), tmp_path / 'deps')}\n")
    result = subprocess.run([str(python), str(CHECK), str(example_wrap.bundle)], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "runtime wheel ok" in result.stdout
    torch = subprocess.run([str(python), "-c", "import torch"], capture_output=True, text=True, cwd=tmp_path)
    assert torch.returncode != 0 and "No module named 'torch'" in torch.stderr
