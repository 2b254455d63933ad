// test_vectors.json's arrays: dtype, shape and base64 of the little-endian row-major bytes.

const TYPES = { uint8: Uint8Array, float32: Float32Array, int64: BigInt64Array };

function base64Bytes(text) {
  if (typeof Buffer !== "undefined") return new Uint8Array(Buffer.from(text, "base64"));
  const raw = atob(text);
  const bytes = new Uint8Array(raw.length);
  for (let i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
  return bytes;
}

export function size(shape) {
  return shape.reduce((n, d) => n * d, 1);
}

/** One encoded array as {data (a typed array), shape, dtype}; a wrong dtype or byte count throws. */
export function decode(entry, where) {
  const Type = TYPES[entry?.dtype];
  if (!Type) throw new Error(`${where}: dtype ${JSON.stringify(entry?.dtype)} is not one of ${Object.keys(TYPES).join(", ")}`);
  const bytes = base64Bytes(entry.data);
  const count = size(entry.shape);
  if (bytes.length !== count * Type.BYTES_PER_ELEMENT) {
    throw new Error(`${where}: ${bytes.length} bytes do not hold a ${entry.dtype} array of shape [${entry.shape}]`);
  }
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const data = new Type(count);
  for (let i = 0; i < count; i++) {
    if (Type === Uint8Array) data[i] = view.getUint8(i);
    else if (Type === Float32Array) data[i] = view.getFloat32(4 * i, true);
    else data[i] = view.getBigInt64(8 * i, true);
  }
  return { data, shape: entry.shape, dtype: entry.dtype };
}

/** Numbers of a typed array (int64 outputs come back from onnxruntime as BigInt64Array). */
export function numbers(data) {
  return data instanceof BigInt64Array ? Array.from(data, Number) : Array.from(data);
}
