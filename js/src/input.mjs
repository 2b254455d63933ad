// The input contract of bundle.json's model.input, enforced as the Python runtime enforces it (Bundle.batch):
// a wrong shape, a NaN or infinite value, or a pixel outside 0..255 is refused, never turned into an action.

import { size } from "./arrays.mjs";

export class InputError extends Error {
  constructor(message) {
    super(message);
    this.name = "InputError";
  }
}

function flatten(value, shape, out, depth = 0) {
  if (Array.isArray(value)) {
    if (shape.length === depth) shape.push(value.length);
    else if (shape[depth] !== value.length) throw new InputError(`observation is a ragged nested array (lengths ${shape[depth]} and ${value.length} at depth ${depth}); give a rectangular array`);
    for (const item of value) flatten(item, shape, out, depth + 1);
  } else {
    if (shape.length !== depth) throw new InputError(`observation is a ragged nested array (a number where depth ${shape.length} needs an array); give a rectangular array`);
    out.push(value);
  }
}

/** {data, shape} of an observation given as nested arrays, a flat array or typed array, or {data, shape}. */
function asArray(obs, obsShape) {
  if (obs && typeof obs === "object" && "data" in obs && "shape" in obs) return { data: obs.data, shape: Array.from(obs.shape) };
  if (ArrayBuffer.isView(obs) || (Array.isArray(obs) && !obs.some(Array.isArray))) {
    const shape = obs.length === size(obsShape) && obsShape.length > 1 ? [...obsShape] : [obs.length];
    return { data: obs, shape };
  }
  if (Array.isArray(obs)) {
    const shape = [];
    const data = [];
    flatten(obs, shape, data);
    return { data, shape };
  }
  throw new InputError(`observation is ${obs === null ? "null" : typeof obs}; give numbers: nested arrays, a typed array, or {data, shape}`);
}

const same = (a, b) => a.length === b.length && a.every((d, i) => d === b[i]);

/** {data (Float32Array or Uint8Array), dims, single} for the graph's `obs` input. */
export function toBatch(obs, contract, obsShape) {
  const { data, shape } = asArray(obs, obsShape);
  const single = same(shape, obsShape);
  if (!single && !same(shape.slice(1), obsShape)) {
    throw new InputError(`observation has shape [${shape}]; this bundle takes [${obsShape}] or a batch [B, ${obsShape}]`);
  }
  if (data.length !== size(shape)) throw new InputError(`observation has ${data.length} values for shape [${shape}] (${size(shape)} expected)`);
  const uint8 = contract.dtype === "uint8";
  if (uint8 && (data instanceof Float32Array || data instanceof Float64Array)) {
    throw new InputError(`observation is a ${data.constructor.name}; this bundle takes uint8 frames exactly as the environment gives them (0..255, unscaled): the scaling the agent expects happens inside the graph`);
  }
  const out = uint8 ? new Uint8Array(data.length) : new Float32Array(data.length);
  let bad = 0;
  for (let i = 0; i < data.length; i++) {
    const value = typeof data[i] === "bigint" ? Number(data[i]) : data[i];
    if (typeof value !== "number") throw new InputError(`observation value ${i} is ${typeof value}; this bundle takes numbers (${contract.dtype})`);
    if (!Number.isFinite(value)) bad++;
    else if (uint8 && (!Number.isInteger(value) || value < 0 || value > 255)) {
      throw new InputError(`observation value ${i} is ${value}; uint8 frames hold whole numbers in 0..255`);
    }
    out[i] = value;
  }
  if (bad) throw new InputError(`observation has ${bad} NaN or infinite value(s); the bundle's action would be meaningless. Check the environment or the preprocessing`);
  return { data: out, dims: single ? [1, ...obsShape] : shape, single };
}
