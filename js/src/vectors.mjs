// Checking a bundle against its test_vectors.json: every output entry within the tolerance recorded beside it.

import { decode, numbers } from "./arrays.mjs";
import { OUTPUTS } from "./bundle.mjs";
import { BundleError } from "./files.mjs";

export const VECTORS = "test_vectors.json";
export const VECTORS_FORMAT = "pwconvert-test-vectors-1";

/** {obs, outputs: {name: {expected, tolerance}}} of a bundle's test_vectors.json. */
export async function readVectors(bundle) {
  const where = bundle.files.where(VECTORS);
  let document;
  try {
    document = JSON.parse(await bundle.files.text(VECTORS));
  } catch (error) {
    throw error instanceof BundleError ? error : new BundleError(`${where}: not valid JSON (${error.message}). Re-run \`pwconvert wrap\`.`);
  }
  if (document.format !== VECTORS_FORMAT) throw new BundleError(`${where}: format is ${JSON.stringify(document.format)}; this runtime reads ${VECTORS_FORMAT}. Re-run \`pwconvert wrap\`.`);
  try {
    const outputs = {};
    for (const name of OUTPUTS) {
      const entry = document.outputs?.[name];
      if (!entry) throw new Error(`outputs.${name} is missing`);
      outputs[name] = { expected: decode(entry.expected, `outputs.${name}.expected`), tolerance: decode(entry.tolerance, `outputs.${name}.tolerance`) };
    }
    return { obs: decode(document.inputs.obs, "inputs.obs"), outputs };
  } catch (error) {
    throw new BundleError(`${where}: ${error.message}. Re-run \`pwconvert wrap\`.`);
  }
}

/** Per output: {entries, outside, maxDiff, used (largest |diff| / tolerance)}; `passed` when nothing is outside. */
export async function checkVectors(bundle) {
  const { obs, outputs } = await readVectors(bundle);
  const got = await bundle.run({ data: obs.data, shape: obs.shape });
  const results = {};
  for (const name of OUTPUTS) {
    const expected = numbers(outputs[name].expected.data);
    const tolerance = outputs[name].tolerance.data;
    const values = numbers(got[name].data);
    const row = { entries: expected.length, outside: 0, maxDiff: 0, used: 0 };
    if (values.length !== expected.length) {
      row.outside = expected.length;
      row.problem = `${values.length} values for ${expected.length} expected`;
    }
    for (let i = 0; i < expected.length && !row.problem; i++) {
      const gap = Math.abs(values[i] - expected[i]);
      if (!(gap <= tolerance[i])) row.outside++;
      if (Number.isFinite(tolerance[i])) {
        row.maxDiff = Math.max(row.maxDiff, gap);
        row.used = Math.max(row.used, tolerance[i] > 0 ? gap / tolerance[i] : gap > 0 ? Infinity : 0);
      }
    }
    results[name] = row;
  }
  return { states: obs.shape[0], results, passed: Object.values(results).every((r) => r.outside === 0) };
}
