"""The JavaScript runtime (js/): check.mjs and the node tests on wrapped bundles, and a page in headless Chromium.

They need node and `npm ci --prefix js`; without them they skip, unless PWCONVERT_REQUIRE_NODE is set (CI sets it),
where a missing node or js/node_modules fails instead.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import struct
import subprocess
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from browser import FLAGS, chromium
from conftest import ROOT, quick_manifest

from pwconvert.pipeline.vectors import decode, encode
from pwconvert.runtime.canonical import number_text
from pwconvert.runtime.integrity import BUNDLE_JSON, TEST_VECTORS_JSON, file_hashes, integrity, meta_text

JS = ROOT / "js"
CHECK = JS / "bin" / "check.mjs"


@pytest.fixture(scope="module")
def node() -> str:
    found = shutil.which("node")
    missing = "node is not installed" if found is None else "js/node_modules is missing (run `npm ci --prefix js`)" if not (JS / "node_modules" / "onnxruntime-node").is_dir() else None
    if missing and os.environ.get("PWCONVERT_REQUIRE_NODE"):
        pytest.fail(f"{missing}, and PWCONVERT_REQUIRE_NODE is set")
    if missing:
        pytest.skip(f"{missing} (CI runs `npm ci --prefix js` and sets PWCONVERT_REQUIRE_NODE)")
    return found


@pytest.fixture(scope="module")
def pixel_bundle(sb3_zoo, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """uint8 frames and continuous actions: a small SAC CNN agent (quick settings: what matters here is the interface)."""
    from pwconvert.manifest import EnvSpec
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.pipeline.wrap import wrap

    folder = tmp_path_factory.mktemp("js-pixels")
    zoo = sb3_zoo("sac-cnn")
    _, space = spaces_of(make_env(EnvSpec(zoo.env_id)), EnvSpec(zoo.env_id))
    ideal = lambda i, sign: [sign if j == i else 0.0 for j in range(space.size)]  # noqa: E731
    actions = [{"name": f"d{i}", "activation": "tanh", "prototypes": [{"name": f"hi{i}", "weight": 1.0, "state": {"ideal": ideal(i, 1.0)}},
                                                                      {"name": f"lo{i}", "weight": -1.0, "state": {"ideal": ideal(i, -1.0)}}]}
               for i in range(space.size)]
    manifest = quick_manifest(folder / "m.yaml", name="dots", env={"id": zoo.env_id}, agent={"format": "sb3", "head": None}, actions=actions)
    return wrap(zoo.path, manifest, folder / "out").bundle


@pytest.fixture(scope="module")
def bundles(example_wrap, lunarlander_wrap, pixel_bundle) -> list[Path]:
    return [example_wrap.bundle, lunarlander_wrap.bundle, pixel_bundle]


def check(node: str, bundle: Path) -> subprocess.CompletedProcess:
    return subprocess.run([node, str(CHECK), str(bundle)], capture_output=True, text=True, timeout=120)


def test_check_mjs_passes_every_output_of_every_bundle(node: str, bundles: list[Path]) -> None:
    for bundle in bundles:
        result = check(node, bundle)
        assert result.returncode == 0, result.stdout + result.stderr
        for name in ("action", "action_values", "similarities", "contributions", "familiarity"):
            assert f"PASS  {name}" in result.stdout
        assert "reproduces its test vectors" in result.stdout


def _forge(bundle: Path, edit) -> None:
    """Edit test_vectors.json and recompute every hash, as a forger would: only the comparison can catch it."""
    path = bundle / TEST_VECTORS_JSON
    document = json.loads(path.read_text())
    edit(document)
    path.write_text(json.dumps(document))
    meta = json.loads((bundle / BUNDLE_JSON).read_text())
    meta["files"] = file_hashes(bundle)
    meta["integrity"] = integrity(meta)
    (bundle / BUNDLE_JSON).write_text(meta_text(meta))


def test_check_mjs_fails_on_a_tampered_test_vector(node: str, bundle_copy: Path) -> None:
    def shift_familiarity(document: dict) -> None:
        entry = document["outputs"]["familiarity"]["expected"]
        values = decode(entry)
        values[0] += 0.5
        entry.update(encode(values))

    path = bundle_copy / TEST_VECTORS_JSON
    original = path.read_text()
    path.write_text(original.replace('"rtol"', '"rtol_"', 1))  # any edit: the recorded sha256 no longer matches
    altered = check(node, bundle_copy)
    assert altered.returncode == 1 and f"{TEST_VECTORS_JSON}: missing or different from the sha256" in altered.stderr
    path.write_text(original)
    _forge(bundle_copy, shift_familiarity)
    forged = check(node, bundle_copy)
    assert forged.returncode == 1, forged.stdout + forged.stderr
    assert "FAIL  familiarity    65/66 entries" in forged.stdout and "PASS  similarities" in forged.stdout
    assert "does NOT reproduce its test vectors" in forged.stdout


def test_check_mjs_refuses_bad_input_with_one_message(node: str, bundle_copy: Path, tmp_path: Path) -> None:
    cases = {
        tmp_path / "nothing": "no such bundle directory",
        tmp_path: "bundle.json: missing. Not a pwconvert bundle",
        bundle_copy / BUNDLE_JSON: "a file, not a bundle directory",
    }
    broken = tmp_path / "broken.pwnet"
    shutil.copytree(bundle_copy, broken)
    (broken / BUNDLE_JSON).write_text("{not json")
    cases[broken] = f"{broken / BUNDLE_JSON}: not valid JSON"
    for path, message in cases.items():
        result = check(node, path)
        assert result.returncode == 2 and message in result.stderr, (path, result.stderr)
        assert result.stderr.count("\n") == 1 and "    at " not in result.stderr  # one line, no stack trace
    usage = subprocess.run([node, str(CHECK)], capture_output=True, text=True, timeout=60)
    assert usage.returncode == 2 and "usage: node js/bin/check.mjs BUNDLE" in usage.stderr


def test_node_tests_pass_on_the_bundles(node: str, bundles: list[Path]) -> None:
    env = {**os.environ, "PWCONVERT_TEST_BUNDLES": os.pathsep.join(map(str, bundles))}
    result = subprocess.run([node, "--test", "test/"], cwd=JS, capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "# fail 0" in result.stdout and "# skipped 0" in result.stdout


def test_python_and_javascript_write_the_same_number_text(node: str) -> None:
    """The hashes of bundle.json are over JCS text: Python's number_text must be JavaScript's String(x) for any double."""
    rng = random.Random(0)
    values = [0.0, 500.0, 1e-5, 1e-7, 1e21, 1e20, 5e-324, 0.1, -2.5, 4.800000190734863, 2.0**53]
    values += [v for v in (struct.unpack("<d", rng.randbytes(8))[0] for _ in range(2000)) if v == v and abs(v) != float("inf")]
    values += [rng.uniform(-1e3, 1e3) for _ in range(500)]
    script = "process.stdout.write(JSON.stringify(JSON.parse(require('fs').readFileSync(0, 'utf8')).map(String)))"
    written = json.loads(subprocess.run([node, "-e", script], input=json.dumps(values), capture_output=True, text=True, timeout=60, check=True).stdout)
    assert [number_text(v) for v in values] == written


class _Handler(SimpleHTTPRequestHandler):
    """Static files with module and wasm types; the page POSTs its result to /result."""

    extensions_map = {**SimpleHTTPRequestHandler.extensions_map, ".mjs": "text/javascript", ".js": "text/javascript", ".wasm": "application/wasm"}

    def do_POST(self) -> None:  # noqa: N802 - the http.server hook's name
        self.server.result = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self.send_response(204)
        self.end_headers()
        self.server.done.set()

    def log_message(self, *args) -> None:
        pass


PAGE = """<!doctype html><meta charset="utf-8"><title>pwconvert js</title>
<script type="module">
const report = (result) => fetch("/result", {method: "POST", body: JSON.stringify(result)});
try {
  const ort = await import("/js/node_modules/onnxruntime-web/dist/ort.wasm.min.mjs");
  ort.env.wasm.numThreads = 1;
  ort.env.wasm.wasmPaths = "/js/node_modules/onnxruntime-web/dist/";
  const { Bundle, checkVectors } = await import("/js/src/index.mjs");
  const bundle = await Bundle.load(new URL("/bundle/", location.href), { ort });
  const checked = await checkVectors(bundle);
  const why = await bundle.explain(new Array(bundle.observationShape.reduce((a, b) => a * b, 1)).fill(0));
  let refused = null;
  try { await bundle.act(new Array(bundle.observationShape.reduce((a, b) => a * b, 1)).fill(NaN)); } catch (e) { refused = e.message; }
  await report({passed: checked.passed, results: checked.results, states: checked.states, deciding: why.deciding[0].name, refused});
} catch (error) {
  await report({error: String(error && error.stack || error)});
}
</script>"""


def test_a_page_runs_the_bundle_through_js_and_onnxruntime_web(node: str, example_wrap, tmp_path: Path) -> None:
    browser_path = chromium()  # a skip, or a failure where .ci/run requires the browser
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text(PAGE)
    (site / "js").symlink_to(JS)
    (site / "bundle").symlink_to(example_wrap.bundle)
    server = ThreadingHTTPServer(("127.0.0.1", 0), partial(_Handler, directory=str(site)))
    server.done, server.result = threading.Event(), None
    threading.Thread(target=server.serve_forever, daemon=True).start()
    browser = subprocess.Popen([browser_path, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", f"http://127.0.0.1:{server.server_port}/index.html"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert server.done.wait(120), "the page never reported a result"
    finally:
        browser.kill()
        browser.wait(30)
        server.shutdown()
    result = server.result
    assert "error" not in result, result.get("error")
    assert result["passed"] and result["states"] == 66, result["results"]
    assert all(r["outside"] == 0 and r["entries"] > 0 for r in result["results"].values())
    assert result["deciding"] in {p["name"] for p in json.loads((example_wrap.bundle / BUNDLE_JSON).read_text())["prototypes"]}
    assert "NaN or infinite" in result["refused"]
