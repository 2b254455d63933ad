"""Interrupted wraps (SIGINT and SIGKILL at random points) leave no partial bundle; reruns succeed; --force;
two wraps of the same inputs give byte-identical bundles; the runtime refuses observations it cannot use."""

from __future__ import annotations

import gc
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import tally
from conftest import EXAMPLE_AGENT, quick_manifest
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.pipeline import collect, package
from pwconvert.pipeline.collect import STORE_PREFIX
from pwconvert.pipeline.validate import validate_bundle
from pwconvert.runtime import Bundle

runner = CliRunner()
SCHEDULE = (("start", 0.3), ("start", 1.0), ("rollout", 0.0), ("rollout", 0.4), ("rollout", 1.0), ("rollout", 1.8),
            ("rollout", 2.8), ("rollout", 4.0))
"""When each wrap is interrupted: seconds after its start (imports, command line), or after its first rollout
began (the split probe on random states, then collection; then training, DAgger, export, writing). Anchored to
the rollouts, the interrupts land mid-wrap however slow or busy the machine is."""
MIN_MID_WRAP = 4
"""Interrupts of SCHEDULE that must land mid-wrap: after the first rollout began, before the bundle was written."""
CHILD = """
import importlib.abc, importlib.machinery, os, sys

class _Hook(importlib.abc.MetaPathFinder):
    # Applied when pwconvert.pipeline.collect loads (inside the console script, so interrupt handling is in place as
    # for users): observations go to a temporary store on disk, as pixel observations do, and each rollout
    # (run_episodes) touches a marker file first, so that the test can tell where an interrupt landed.
    def find_spec(self, name, path, target=None):
        if name != 'pwconvert.pipeline.collect':
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        run = spec.loader.exec_module
        def exec_module(module):
            run(module)
            module.ON_DISK_ELEMENTS = 1
            rollout = module.run_episodes
            def marked(*args, **kwargs):
                open(os.environ['PWCONVERT_TEST_ROLLOUT'], 'w').close()
                return rollout(*args, **kwargs)
            module.run_episodes = marked
        spec.loader.exec_module = exec_module
        return spec

sys.meta_path.insert(0, _Hook())
from pwconvert.cli.console import entry
sys.argv[0] = 'pwconvert'
entry()
"""
"""The console script's code (pwconvert.cli.console.entry) with the hook above."""


class Wraps:
    """`pwconvert wrap` subprocesses with their own temporary directory (TMPDIR), so that nothing another pwconvert
    on this machine leaves in the shared one is mistaken for theirs, and a marker file for the first rollout."""

    def __init__(self, root: Path) -> None:
        self.tmp = root / "tmp"
        self.tmp.mkdir()
        self.marker = root / "rollout"

    def start(self, manifest: Path, out: Path, *extra: str) -> subprocess.Popen:
        self.marker.unlink(missing_ok=True)
        env = {**os.environ, "TMPDIR": str(self.tmp), "PWCONVERT_TEST_ROLLOUT": str(self.marker)}
        return subprocess.Popen([sys.executable, "-c", CHILD, "wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress", *extra],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)

    def interrupt(self, process: subprocess.Popen, sig: signal.Signals, anchor: str, delay: float) -> tuple[str, bool]:
        """Send `sig` `delay` s after the anchor; (output, whether a rollout had begun when it was sent)."""
        if anchor == "rollout":
            deadline = time.monotonic() + 120
            while not self.marker.exists() and process.poll() is None and time.monotonic() < deadline:
                time.sleep(0.005)
        time.sleep(delay)
        began = self.marker.exists()
        process.send_signal(sig)
        output, _ = process.communicate(timeout=120)
        return output, began

    def leftovers(self, out: Path) -> list[str]:
        """Staging directories beside the bundle and observation stores in this test's own temporary directory."""
        staging = [p.name for p in out.glob(".*")] if out.exists() else []
        return staging + [p.name for p in self.tmp.glob(f"{STORE_PREFIX}*")]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_an_interrupted_wrap_never_leaves_a_partial_bundle(sig: signal.Signals, tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml")
    out = tmp_path / "out"
    bundle = out / "cartpole.pwnet"
    wraps = Wraps(tmp_path)
    mid_wrap, stores_left = 0, 0
    for anchor, delay in SCHEDULE:
        process = wraps.start(manifest, out)
        output, began = wraps.interrupt(process, sig, anchor, delay)
        finished = process.returncode == 0
        # killed after the bundle was swapped into place (while printing, exiting): complete, not partial
        written = bundle.exists() and validate_bundle(bundle).passed
        tally.tried("interruptions" if not (finished or written) else "interruptions that came after the bundle was written")
        partial = bundle.exists() and not written
        traceback = "Traceback" in output
        if partial or traceback:
            tally.failed("interruptions")
        assert not partial, f"partial bundle after {sig.name} at {anchor} + {delay} s"
        assert not traceback, output
        if not (finished or written):
            mid_wrap += began
            if sig == signal.SIGINT:  # click answers an interrupt while it parses the command line itself
                assert (process.returncode == 130 and "nothing was written" in output) or (process.returncode == 1 and "Aborted" in output), output
            else:
                assert process.returncode == -signal.SIGKILL
        left = wraps.leftovers(out)
        if sig == signal.SIGINT:
            assert left == [], (anchor, delay, left)  # an interrupted wrap cleans up after itself
        else:
            stores_left += any(name.startswith(f"{STORE_PREFIX}{process.pid}.") for name in left)
        if written:  # the wrap beat the signal: a complete bundle; start clean again
            shutil.rmtree(bundle)
    tally.tried("interruptions mid-wrap", mid_wrap)
    assert mid_wrap >= MIN_MID_WRAP, f"only {mid_wrap} of {len(SCHEDULE)} interrupts landed between the first rollout and the bundle"
    if sig == signal.SIGKILL:
        assert stores_left >= 1  # SIGKILL skips all cleanup: there was something for the next wraps to clean
    rerun = wraps.start(manifest, out)
    output, _ = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, output
    assert validate_bundle(bundle).passed
    assert wraps.leftovers(out) == []  # killed wraps' leftovers were cleaned, and the rerun left none of its own


def test_an_existing_bundle_is_replaced_only_with_force_and_survives_interruption(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml")
    out = tmp_path / "out"
    first = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress"])
    assert first.exit_code == 0, first.output
    bundle = out / "cartpole.pwnet"
    before = (bundle / "bundle.json").read_text()
    again = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress"])
    assert again.exit_code == 2 and "already exists" in again.output and "--force" in again.output
    wraps = Wraps(tmp_path)
    mid_wrap = 0
    for sig, delay in ((signal.SIGKILL, 0.5), (signal.SIGINT, 1.5), (signal.SIGKILL, 3.0)):
        process = wraps.start(manifest, out, "--force", "--seed", "7")
        _, began = wraps.interrupt(process, sig, "rollout", delay)
        tally.tried("interruptions" if process.returncode != 0 else "interruptions that came after the bundle was written")
        if process.returncode != 0 and (bundle / "bundle.json").read_text() != before:
            tally.failed("interruptions")
        if process.returncode == 0:
            before = (bundle / "bundle.json").read_text()
        mid_wrap += began and process.returncode != 0
        assert (bundle / "bundle.json").read_text() == before and validate_bundle(bundle).passed
    assert mid_wrap >= 2, f"only {mid_wrap} of 3 interrupts landed while the replacement was being made"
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
        "from pwconvert.cli import console\n"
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


def _interrupted_right_after_mkdtemp(module, sig: signal.Signals, monkeypatch) -> None:
    """`module`'s mkdtemp sends `sig` to this process as soon as the folder exists, whose handler raises
    KeyboardInterrupt (as the console script's does): the worst moment for the folder to be left behind."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    made = tempfile.mkdtemp

    def mkdtemp(*args, **kwargs):
        folder = made(*args, **kwargs)
        signal.raise_signal(sig)
        return folder

    monkeypatch.setattr(module.tempfile, "mkdtemp", mkdtemp)
    signal.signal(sig, interrupt)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGALRM], ids=["SIGINT", "SIGTERM", "SIGALRM"])
def test_an_interrupt_just_after_a_temporary_folder_is_made_leaves_nothing(sig: signal.Signals, tmp_path: Path, monkeypatch) -> None:
    """The observation store and the bundle's staging directory: SIGALRM is the console script's retry of an
    interrupt that landed inside an import."""
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", None)
    previous = signal.getsignal(sig)
    try:
        _interrupted_right_after_mkdtemp(collect, sig, monkeypatch)
        store = collect.ObsStore()
        with pytest.raises(KeyboardInterrupt):
            store.append(np.zeros((2, collect.ON_DISK_ELEMENTS), np.uint8))
        del store
        gc.collect()
        assert list((tmp_path / "tmp").iterdir()) == []

        out = tmp_path / "out"
        _interrupted_right_after_mkdtemp(package, sig, monkeypatch)
        with pytest.raises(KeyboardInterrupt):
            package.write_bundle(out, SimpleNamespace(name="demo"))
        assert list(out.iterdir()) == []
    finally:
        signal.signal(sig, previous)
