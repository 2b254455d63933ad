// RFC 8785 (JCS) canonical JSON: the text bundle.json's integrity hashes are taken over (pwconvert/runtime/canonical.py
// writes the same text). JSON.stringify already writes JCS numbers and strings; JCS adds sorted keys (UTF-16 code
// units, which is what Array.prototype.sort compares) and no whitespace.

export function canonical(value) {
  if (value === null || typeof value !== "object") {
    if (typeof value === "number" && !Number.isFinite(value)) throw new TypeError(`${value} has no JSON form`);
    return JSON.stringify(value);
  }
  if (Array.isArray(value)) return `[${value.map(canonical).join(",")}]`;
  return `{${Object.keys(value).sort().map((key) => `${JSON.stringify(key)}:${canonical(value[key])}`).join(",")}}`;
}

export async function sha256Hex(bytes) {
  const digest = await globalThis.crypto.subtle.digest("SHA-256", bytes);
  return Array.from(new Uint8Array(digest), (b) => b.toString(16).padStart(2, "0")).join("");
}
