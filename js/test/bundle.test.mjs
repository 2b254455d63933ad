// Against real bundles: PWCONVERT_TEST_BUNDLES lists NAME.pwnet directories (tests/test_js.py passes the examples').
import assert from "node:assert/strict";
import { cp, mkdtemp, readFile, writeFile } from "node:fs/promises";
import { tmpdir } from "node:os";
import path from "node:path";
import { test } from "node:test";

import { Bundle, InputError, IntegrityError, checkVectors, readVectors } from "../src/index.mjs";
import { numbers, size } from "../src/arrays.mjs";

const bundles = (process.env.PWCONVERT_TEST_BUNDLES ?? "").split(path.delimiter).filter(Boolean);
const skip = bundles.length ? false : "set PWCONVERT_TEST_BUNDLES to bundle directories (tests/test_js.py does)";

async function copy(dir) {
  const target = path.join(await mkdtemp(path.join(tmpdir(), "pwnet-")), path.basename(dir));
  await cp(dir, target, { recursive: true });
  return target;
}

for (const dir of bundles.length ? bundles : ["(none)"]) {
  test(`${path.basename(dir)}: act and explain reproduce the test vectors`, { skip }, async () => {
    const bundle = await Bundle.load(dir);
    const report = await checkVectors(bundle);
    assert.ok(report.passed, JSON.stringify(report.results));
    const { obs, outputs } = await readVectors(bundle);
    const width = size(bundle.observationShape);
    const expected = numbers(outputs.action.expected.data);
    const m = bundle.discrete ? 1 : bundle.actionNames.length;
    for (const row of [0, obs.shape[0] - 1]) {
      const one = { data: obs.data.slice(row * width, (row + 1) * width), shape: bundle.observationShape };
      const action = await bundle.act(one);
      const why = await bundle.explain(one);
      const tolerance = outputs.action.tolerance.data;
      if (bundle.discrete) {
        if (tolerance[row] === 0) assert.equal(action, expected[row]);
        assert.equal(why.action, action);
        assert.equal(why.deciding[0].action, action - bundle.start);
        assert.equal(why.actionName, bundle.actionNames[action - bundle.start]);
      } else {
        assert.equal(action.length, m);
        why.action.forEach((a, i) => assert.ok(Math.abs(a - expected[row * m + i]) <= tolerance[row * m + i]));
        assert.equal(why.deciding.length, m);
      }
      const p = bundle.prototypes.length;
      why.contributions.forEach((c, j) => assert.ok(Math.abs(c - bundle.prototypes[j].weight * why.similarities[j]) < 1e-4));
      const mean = why.similarities.reduce((a, b) => a + b, 0) / p;
      assert.ok(Math.abs(why.familiarity - mean) < 1e-4);
      assert.equal(why.mostSimilar.index, why.similarities.indexOf(Math.max(...why.similarities)));
      assert.equal(typeof why.unfamiliar, bundle.familiarityThreshold === null ? "object" : "boolean");
    }
    const batch = await bundle.act({ data: obs.data, shape: obs.shape });
    assert.equal(batch.length, obs.shape[0]);
  });

  test(`${path.basename(dir)}: bad input is refused, never turned into an action`, { skip }, async () => {
    const bundle = await Bundle.load(dir);
    const width = size(bundle.observationShape);
    const pixels = bundle.input.dtype === "uint8";
    const good = Array.from({ length: width }, () => (pixels ? 7 : 0.1));
    const wrong = Array.from({ length: width + 1 }, () => 0);
    await assert.rejects(bundle.act(wrong), (e) => e instanceof InputError && /shape/.test(e.message));
    await assert.rejects(bundle.act(good.map((v, i) => (i === 0 ? NaN : v))), /NaN or infinite/);
    await assert.rejects(bundle.explain({ data: [...good, ...good], shape: [2, ...bundle.observationShape] }), /explain takes one observation/);
    if (pixels) {
      await assert.rejects(bundle.act(good.map((v, i) => (i === 0 ? 300 : v))), /0\.\.255/);
      await assert.rejects(bundle.act(Float32Array.from(good)), /uint8 frames/);
    } else {
      await assert.rejects(bundle.act(good.map((v, i) => (i === 0 ? Infinity : v))), /NaN or infinite/);
    }
    await bundle.act(good); // the same observation, well formed, is taken
  });

  test(`${path.basename(dir)}: an edited bundle.json or model.onnx is refused`, { skip }, async () => {
    const edited = await copy(dir);
    const metaPath = path.join(edited, "bundle.json");
    const meta = JSON.parse(await readFile(metaPath, "utf8"));
    meta.prototypes[0].weight = -meta.prototypes[0].weight;
    await writeFile(metaPath, JSON.stringify(meta, null, 2) + "\n");
    await assert.rejects(Bundle.load(edited), (e) => e instanceof IntegrityError && /integrity\.content_sha256/.test(e.message));
    const corrupted = await copy(dir);
    const model = path.join(corrupted, "model.onnx");
    const bytes = await readFile(model);
    bytes[bytes.length - 1] ^= 1;
    await writeFile(model, bytes);
    await assert.rejects(Bundle.load(corrupted), (e) => e instanceof IntegrityError && e.message.includes("model.onnx"));
    const unchecked = await Bundle.load(edited, { verify: false }); // without verification it opens: the hashes are what refused it
    assert.equal(unchecked.prototypes[0].weight, meta.prototypes[0].weight);
  });
}
