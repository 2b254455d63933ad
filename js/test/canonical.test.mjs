import assert from "node:assert/strict";
import { test } from "node:test";

import { canonical, sha256Hex } from "../src/canonical.mjs";

test("canonical JSON sorts keys by UTF-16 code units and writes ECMAScript numbers", () => {
  const text = '{"b": 500.0, "a": [1e-7, 0.00001, 1.5e300, -0.0, "\\u00e9\\n"], "\\ud83d\\ude00": 1, "\\uff61": 2, "c": {"z": null, "y": true}}';
  assert.equal(canonical(JSON.parse(text)), '{"a":[1e-7,0.00001,1.5e+300,0,"é\\n"],"b":500,"c":{"y":true,"z":null},"😀":1,"｡":2}');
});

test("canonical JSON refuses what has no JSON form", () => {
  assert.throws(() => canonical({ x: Infinity }), /no JSON form/);
  assert.throws(() => canonical([NaN]), /no JSON form/);
});

test("sha256 of bytes, as hex", async () => {
  assert.equal(await sha256Hex(new TextEncoder().encode("abc")), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
});
