import assert from "node:assert/strict";
import { test } from "node:test";

import { InputError, toBatch } from "../src/input.mjs";

const floats = { dtype: "float32" };
const pixels = { dtype: "uint8" };

test("one observation becomes a batch of one; a batch keeps its rows", () => {
  assert.deepEqual(toBatch([1, 2, 3, 4], floats, [4]).dims, [1, 4]);
  assert.equal(toBatch([1, 2, 3, 4], floats, [4]).single, true);
  const batch = toBatch([[1, 2, 3, 4], [5, 6, 7, 8]], floats, [4]);
  assert.deepEqual([batch.dims, batch.single, Array.from(batch.data)], [[2, 4], false, [1, 2, 3, 4, 5, 6, 7, 8]]);
  assert.deepEqual(toBatch(new Uint8Array(12), pixels, [3, 2, 2]).dims, [1, 3, 2, 2]);
  assert.deepEqual(toBatch({ data: new Float32Array(8), shape: [2, 4] }, floats, [4]).dims, [2, 4]);
});

test("a wrong shape, a NaN or infinity, and a pixel outside 0..255 are refused with the fix", () => {
  assert.throws(() => toBatch([1, 2, 3], floats, [4]), (e) => e instanceof InputError && /shape \[3\]; this bundle takes \[4\]/.test(e.message));
  assert.throws(() => toBatch([[1, 2], [3]], floats, [2]), /ragged/);
  assert.throws(() => toBatch([1, NaN, 3, 4], floats, [4]), /1 NaN or infinite value/);
  assert.throws(() => toBatch([1, Infinity, -Infinity, 4], floats, [4]), /2 NaN or infinite value/);
  assert.throws(() => toBatch([0, 256], pixels, [2]), /0\.\.255/);
  assert.throws(() => toBatch([0, 1.5], pixels, [2]), /whole numbers/);
  assert.throws(() => toBatch(new Float32Array(2), pixels, [2]), /uint8 frames exactly as the environment gives them/);
  assert.throws(() => toBatch(["1", 2], floats, [2]), /takes numbers/);
  assert.throws(() => toBatch(null, floats, [2]), /observation is null/);
});
