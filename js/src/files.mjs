// Reading a bundle's files: from a directory in Node, or from a URL (a browser, or Node's fetch).

export class BundleError extends Error {
  // Not a bundle this runtime can open: a wrong path, an unreadable or unsupported bundle.json, an old runtime.
  constructor(message) {
    super(message);
    this.name = "BundleError";
  }
}

export class IntegrityError extends BundleError {
  // A bundle that is not what `pwconvert wrap` wrote: bundle.json edited, or a file differs from its recorded sha256.
  constructor(message) {
    super(message);
    this.name = "IntegrityError";
  }
}

const isNode = typeof process !== "undefined" && Boolean(process.versions?.node);

function urlOf(source) {
  if (source instanceof URL) return source;
  if (/^[a-z][a-z0-9+.-]*:/i.test(source) && !/^[a-z]:[\\/]/i.test(source)) return new URL(source);
  return isNode ? null : new URL(source, globalThis.location?.href);
}

/** {where(rel), bytes(rel), text(rel)} for a bundle directory (path) or base URL. */
export async function openSource(source) {
  let url = urlOf(source);
  if (url && url.protocol === "file:" && isNode) {
    const { fileURLToPath } = await import("node:url");
    source = fileURLToPath(url);
    url = null;
  }
  if (url) {
    const base = new URL(url.href.endsWith("/") ? url.href : `${url.href}/`);
    const where = (rel) => new URL(rel, base).href;
    const bytes = async (rel) => {
      let response;
      try {
        response = await fetch(where(rel));
      } catch (error) {
        throw new BundleError(`${where(rel)}: could not be fetched (${error.message}). Serve the NAME.pwnet directory over HTTP and pass its URL.`);
      }
      if (!response.ok) throw new BundleError(`${where(rel)}: HTTP ${response.status}. Pass the URL of the NAME.pwnet directory that pwconvert wrap wrote.`);
      return new Uint8Array(await response.arrayBuffer());
    };
    return { where, bytes, text: async (rel) => new TextDecoder().decode(await bytes(rel)) };
  }
  const { readFile, stat } = await import("node:fs/promises");
  const path = await import("node:path");
  const root = String(source);
  const info = await stat(root).catch(() => null);
  if (!info) throw new BundleError(`${root}: no such bundle directory. Pass the NAME.pwnet directory that \`pwconvert wrap\` wrote.`);
  if (!info.isDirectory()) throw new BundleError(`${root}: a file, not a bundle directory. Pass the NAME.pwnet directory that \`pwconvert wrap\` wrote.`);
  const where = (rel) => path.join(root, ...rel.split("/"));
  const bytes = async (rel) => {
    try {
      return new Uint8Array(await readFile(where(rel)));
    } catch (error) {
      const missing = error.code === "ENOENT";
      throw new BundleError(`${where(rel)}: ${missing ? "missing" : error.message}. ${rel === "bundle.json" ? "Not a pwconvert bundle: pass" : "The bundle is incomplete: re-run \`pwconvert wrap\` for"} the NAME.pwnet directory.`);
    }
  };
  return { where, bytes, text: async (rel) => new TextDecoder().decode(await bytes(rel)) };
}
