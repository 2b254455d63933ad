"""Interrupted wraps (SIGINT and SIGKILL at random points) leave no partial bundle; reruns succeed; --force;
two wraps of the same inputs give byte-identical bundles; the runtime refuses observations it cannot use."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import tally
from conftest import EXAMPLE_AGENT, quick_manifest
from typer.testing import CliRunner

from pwconvert.cli import app
from pwconvert.runtime import Bundle
from pwconvert.validate import validate_bundle

runner = CliRunner()
KILL_AFTER = (0.3, 1.0, 1.8, 2.6, 3.4, 4.2, 5.0, 6.0)
"""Seconds after the start at which a wrap is interrupted: imports, collection, training, export, writing."""


def _start(manifest: Path, out: Path, *extra: str) -> subprocess.Popen:
    code = "import sys; from pwconvert.console import entry; sys.argv[0] = 'pwconvert'; entry()"  # what the console script runs
    return subprocess.Popen([sys.executable, "-c", code, "wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _leftovers(out: Path) -> list[str]:
    staging = [p.name for p in out.glob(".*")] if out.exists() else []
    stores = [p.name for p in Path(tempfile.gettempdir()).glob("pwconvert-obs-*")]
    return staging + stores


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_an_interrupted_wrap_never_leaves_a_partial_bundle(sig: signal.Signals, tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml")
    out = tmp_path / "out"
    bundle = out / "cartpole.pwnet"
    for delay in KILL_AFTER:
        process = _start(manifest, out)
        time.sleep(delay)
        process.send_signal(sig)
        output, _ = process.communicate(timeout=120)
        finished = process.returncode == 0
        # killed after the bundle was swapped into place (while printing, exiting): complete, not partial
        written = bundle.exists() and validate_bundle(bundle).passed
        tally.tried("interruptions" if not (finished or written) else "interruptions that came after the bundle was written")
        partial = bundle.exists() and not written
        traceback = "Traceback" in output
        if partial or traceback:
            tally.failed("interruptions")
        assert not partial, f"partial bundle after {sig.name} at {delay} s"
        assert not traceback, output
        if sig == signal.SIGINT and not (finished or written):  # click answers an interrupt while it parses the command line itself
            assert (process.returncode == 130 and "nothing was written" in output) or (process.returncode == 1 and "Aborted" in output), output
        if written:  # the wrap beat the signal: a complete bundle; start clean again
            import shutil

            shutil.rmtree(bundle)
    rerun = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress"])
    assert rerun.exit_code == 0, rerun.output
    assert validate_bundle(bundle).passed
    assert not [name for name in _leftovers(out) if str(os.getpid()) not in name], _leftovers(out)  # killed wraps' leftovers were cleaned


def test_an_existing_bundle_is_replaced_only_with_force_and_survives_interruption(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml")
    out = tmp_path / "out"
    first = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress"])
    assert first.exit_code == 0, first.output
    bundle = out / "cartpole.pwnet"
    before = (bundle / "bundle.json").read_text()
    again = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress"])
    assert again.exit_code == 2 and "already exists" in again.output and "--force" in again.output
    for sig, delay in ((signal.SIGKILL, 2.5), (signal.SIGINT, 3.5), (signal.SIGKILL, 4.5)):
        process = _start(manifest, out, "--force", "--seed", "7")
        time.sleep(delay)
        process.send_signal(sig)
        process.communicate(timeout=120)
        tally.tried("interruptions" if process.returncode != 0 else "interruptions that came after the bundle was written")
        if process.returncode != 0 and (bundle / "bundle.json").read_text() != before:
            tally.failed("interruptions")
        if process.returncode == 0:
            before = (bundle / "bundle.json").read_text()
        assert (bundle / "bundle.json").read_text() == before and validate_bundle(bundle).passed
    forced = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress", "--force", "--seed", "3"])
    assert forced.exit_code == 0, forced.output
    assert json.loads((bundle / "bundle.json").read_text())["data"]["seed"] == 3


def test_two_wraps_of_the_same_inputs_are_byte_identical(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml")
    bundles = []
    for name in ("a", "b"):
        result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / name), "--no-progress"])
        assert result.exit_code == 0, result.output
        bundles.append(tmp_path / name / "cartpole.pwnet")
    a, b = bundles
    files = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file())
    for name in files:
        if name != "bundle.json":
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    meta_a, meta_b = (json.loads((x / "bundle.json").read_text()) for x in bundles)
    assert meta_a["integrity"]["content_sha256"] == meta_b["integrity"]["content_sha256"]
    for meta in (meta_a, meta_b):  # the run section (creation time, timings) is all that may differ
        meta.pop("run")
        meta["integrity"].pop("run_sha256")
    assert [k for k in meta_a if meta_a[k] != meta_b.get(k)] == []
    assert json.dumps(meta_a, indent=2) == json.dumps(meta_b, indent=2)


def test_the_runtime_refuses_observations_it_cannot_use(example_wrap) -> None:
    bundle = Bundle.load(example_wrap.bundle)
    good = np.zeros(4, np.float32)
    assert bundle.act(good) in (0, 1) and bundle.act(good.astype(np.float64)) in (0, 1)
    bad = {
        "wrong shape": np.zeros(5, np.float32),
        "wrong batch shape": np.zeros((3, 5), np.float32),
        "text": np.array(["a", "b", "c", "d"]),
        "objects": np.array([object()] * 4, dtype=object),
        "NaN": np.array([0.0, np.nan, 0.0, 0.0], np.float32),
        "infinity": np.array([[0.0, 0.0, np.inf, 0.0]] * 2, np.float32),
    }
    for label, obs in bad.items():
        tally.tried("bad runtime inputs")
        with pytest.raises(ValueError) as caught:
            bundle.act(obs)
        assert any(word in str(caught.value) for word in ("shape", "dtype", "NaN")), (label, caught.value)


def test_an_interrupt_a_finalizer_swallowed_is_raised_again() -> None:
    """Python prints and drops an exception raised in a finalizer; the console script raises the interrupt again."""
    code = (
        "import signal, sys, time\n"
        "from pwconvert import console\n"
        "signal.signal(signal.SIGALRM, console._interrupt); sys.unraisablehook = console._unraisable\n"
        "class Finalized:\n"
        "    def __del__(self): raise KeyboardInterrupt\n"
        "try:\n"
        "    Finalized(); time.sleep(2); print('lost')\n"
        "except KeyboardInterrupt:\n"
        "    print('raised again')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "raised again" and "Exception ignored" not in done.stderr, done.stdout + done.stderr
