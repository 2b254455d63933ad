"""Build the `pwconvert-runtime` wheel from this source tree: `pwconvert.runtime` for apps, numpy and onnxruntime only.

    python packaging/runtime_wheel.py -o dist/

`pip install pwconvert` stays the whole tool (README's setup, the CLI); an app that only runs bundles installs
`pwconvert-runtime` instead and gets the same `from pwconvert.runtime import Bundle` without torch, gymnasium or
scikit-learn. Both distributions hold the same files for these modules, so an environment has one or the other.
Its version and the numpy and onnxruntime requirements are read from pyproject.toml, so the two cannot drift.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
NAME = "pwconvert-runtime"
MODULES = ("pwconvert/__init__.py", "pwconvert/errors.py", "pwconvert/spaces.py", "pwconvert/runtime")
"""What `pwconvert.runtime` imports (tests/test_runtime_wheel.py checks that the wheel's import needs nothing else)."""
REQUIRES = ("numpy", "onnxruntime")


def project_text() -> str:
    """pyproject.toml of the runtime distribution, from the main one's version, Python and requirement ranges."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requires = [r for r in project["dependencies"] if re.split(r"[<>=!~\[ ;]", r, maxsplit=1)[0] in REQUIRES]
    if len(requires) != len(REQUIRES):
        sys.exit(f"pyproject.toml: project.dependencies must name each of {', '.join(REQUIRES)} once; found {requires}")
    return "\n".join([
        "[build-system]",
        'requires = ["setuptools>=68", "wheel"]',
        'build-backend = "setuptools.build_meta"',
        "",
        "[project]",
        f"name = {json.dumps(NAME)}",
        f"version = {json.dumps(project['version'])}",
        'description = "Run pwconvert bundles (NAME.pwnet) in an app: pwconvert.runtime with numpy and onnxruntime only."',
        f"requires-python = {json.dumps(project['requires-python'])}",
        f"license = {json.dumps(project['license'])}",
        f"dependencies = {json.dumps(requires)}",
        "",
        "[tool.setuptools]",
        'packages = ["pwconvert", "pwconvert.runtime"]',
        "",
    ])


def build(out: Path, isolated: bool = True) -> Path:
    """Stage the runtime's modules with their own pyproject.toml, build the wheel into `out`, return its path.

    `isolated`: pip builds in a fresh environment with the build-system requirements from the index (as for the
    full wheel); without, with this interpreter's setuptools (offline, for the tests)."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp)
        for rel in MODULES:
            source, target = ROOT / rel, stage / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            if source.is_dir():
                shutil.copytree(source, target, ignore=shutil.ignore_patterns("__pycache__"))
            else:
                shutil.copy2(source, target)
        shutil.copy2(ROOT / "LICENSE", stage / "LICENSE")
        (stage / "pyproject.toml").write_text(project_text())
        before = set(out.glob("*.whl"))
        isolation = [] if isolated else ["--no-build-isolation"]
        subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-q", "-w", str(out), str(stage)], check=True)
    built = sorted(set(out.glob("pwconvert_runtime-*.whl")) - before) or sorted(out.glob("pwconvert_runtime-*.whl"))
    return built[-1]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", type=Path, default=ROOT / "dist")
    parser.add_argument("--no-build-isolation", action="store_true", help="build with this interpreter's setuptools (offline)")
    args = parser.parse_args()
    print(build(args.out, isolated=not args.no_build_isolation))
