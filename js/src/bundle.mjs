// A loaded NAME.pwnet/ bundle: act and explain over onnxruntime-node or onnxruntime-web, reading the explanation
// (similarities, contributions W' * sim, familiarity) off the graph's own outputs, as pwconvert.runtime does.

import { numbers } from "./arrays.mjs";
import { canonical, sha256Hex } from "./canonical.mjs";
import { BundleError, IntegrityError, openSource } from "./files.mjs";
import { InputError, toBatch } from "./input.mjs";

export const OUTPUTS = ["action", "action_values", "similarities", "contributions", "familiarity"];
export const HASH_SCHEME = "sha256-rfc8785";
export const FORMAT_VERSION = 1;

/** The ort module: the one given, a page's global `ort`, else onnxruntime-node in Node or onnxruntime-web elsewhere. */
async function chooseOrt(given) {
  if (given) return given;
  if (globalThis.ort?.InferenceSession) return globalThis.ort;
  const isNode = typeof process !== "undefined" && Boolean(process.versions?.node);
  return import(isNode ? "onnxruntime-node" : "onnxruntime-web");
}

const version = (text) => String(text).split(/[.+-]/).slice(0, 2).map(Number);
const older = (a, b) => a[0] < b[0] || (a[0] === b[0] && a[1] < b[1]);

/** Refuse a bundle whose bundle.json or files differ from what `pwconvert wrap` recorded. */
async function verify(meta, files) {
  const recorded = meta.integrity ?? {};
  if (recorded.scheme !== HASH_SCHEME) {
    throw new BundleError(`${files.where("bundle.json")}: integrity.scheme is ${JSON.stringify(recorded.scheme)}; this runtime checks ${HASH_SCHEME}. Re-run \`pwconvert wrap\` with this pwconvert.`);
  }
  const content = Object.fromEntries(Object.entries(meta).filter(([key]) => key !== "integrity" && key !== "run"));
  const encode = (value) => new TextEncoder().encode(canonical(value));
  if ((await sha256Hex(encode(content))) !== recorded.content_sha256 || (await sha256Hex(encode(meta.run ?? null))) !== recorded.run_sha256) {
    throw new IntegrityError(`${files.where("bundle.json")}: edited since \`pwconvert wrap\` wrote it (its content no longer matches integrity.content_sha256); the prototype names, W', thresholds or file paths it gives cannot be trusted. Restore the bundle or re-run \`pwconvert wrap\`.`);
  }
  if (!meta.files?.["model.onnx"]) throw new IntegrityError(`${files.where("bundle.json")}: records no hash for model.onnx; not a complete bundle. Re-run \`pwconvert wrap\`.`);
  const loaded = {};
  for (const [rel, expected] of Object.entries(meta.files)) {
    const bytes = await files.bytes(rel).catch(() => null);
    if (!bytes || (await sha256Hex(bytes)) !== expected) {
      throw new IntegrityError(`${files.where(rel)}: missing or different from the sha256 recorded in bundle.json; the bundle was modified or corrupted. Run \`pwconvert validate\` on it, or re-run \`pwconvert wrap\`.`);
    }
    loaded[rel] = bytes;
  }
  return loaded;
}

export class Bundle {
  constructor(meta, session, ort, files) {
    this.meta = meta;
    this.session = session;
    this.ort = ort;
    this.files = files;
    this.input = meta.model.input;
    this.observationShape = meta.observation_space.shape;
    this.discrete = meta.action_space.type === "discrete";
    this.start = this.discrete ? meta.action_space.start ?? 0 : 0;
    this.actionNames = meta.actions.map((a) => a.name);
    this.prototypes = meta.prototypes.map((p, index) => ({
      index, name: p.name, action: p.action, actionName: this.actionNames[p.action], weight: p.weight,
      image: files.where(p.image), state: files.where(p.state),
    }));
    this.familiarityThreshold = meta.familiarity?.threshold ?? null;
  }

  /**
   * Open a bundle: a directory path (Node) or a URL. Options: `ort` (the onnxruntime module to use), `verify`
   * (default true: refuse an edited bundle.json or a file that differs from its sha256), `sessionOptions`.
   */
  static async load(source, { ort, verify: check = true, sessionOptions } = {}) {
    const files = await openSource(source);
    let meta;
    try {
      meta = JSON.parse(await files.text("bundle.json"));
    } catch (error) {
      throw error instanceof BundleError ? error : new BundleError(`${files.where("bundle.json")}: not valid JSON (${error.message}); the bundle is corrupted. Re-run \`pwconvert wrap\`.`);
    }
    if (meta.pwconvert_bundle !== FORMAT_VERSION) {
      throw new BundleError(`${files.where("bundle.json")}: pwconvert_bundle is ${JSON.stringify(meta.pwconvert_bundle)}; this runtime reads bundle format ${FORMAT_VERSION}. Use the pwconvert-runtime release that matches the pwconvert that wrapped it.`);
    }
    const loaded = check ? await verify(meta, files) : {};
    const runtime = await chooseOrt(ort);
    const installed = runtime.env?.versions?.common;
    const required = meta.model?.requires?.onnxruntime;
    if (required && installed && older(version(installed), version(required))) {
      throw new BundleError(`${files.where("bundle.json")}: model.requires.onnxruntime is ${required}, but onnxruntime ${installed} is loaded. Upgrade onnxruntime-node / onnxruntime-web to >= ${required}.`);
    }
    const model = loaded["model.onnx"] ?? (await files.bytes("model.onnx"));
    const session = await runtime.InferenceSession.create(model, sessionOptions ?? {});
    const missing = OUTPUTS.filter((name) => !session.outputNames.includes(name));
    if (missing.length) {
      throw new BundleError(`${files.where("model.onnx")}: the graph has no ${missing.join(", ")} output(s); it was made by an older pwconvert. Re-run \`pwconvert wrap\`.`);
    }
    return new Bundle(meta, session, runtime, files);
  }

  /** The graph's input tensor for `obs` (one observation or a batch); bad input throws InputError. */
  batch(obs) {
    const { data, dims, single } = toBatch(obs, this.input, this.observationShape);
    return { tensor: new this.ort.Tensor(this.input.dtype, data, dims), single, rows: dims[0] };
  }

  /** Every output (OUTPUTS) for a batch, as {name: {data, dims}}; int64 actions become plain numbers. */
  async run(obs, names = OUTPUTS) {
    const { tensor } = this.batch(obs);
    const out = await this.session.run({ obs: tensor }, names);
    return Object.fromEntries(names.map((name) => [name, { data: name === "action" && this.discrete ? numbers(out[name].data) : out[name].data, dims: out[name].dims }]));
  }

  /** What env.step takes: a number (discrete) or a Float32Array (continuous); an array of them for a batch. */
  async act(obs) {
    const { tensor, single, rows } = this.batch(obs);
    const { action } = await this.session.run({ obs: tensor }, ["action"]);
    const values = this.discrete ? numbers(action.data) : action.data;
    const width = this.discrete ? 1 : action.dims[1];
    const row = (i) => (this.discrete ? values[i] : values.slice(i * width, (i + 1) * width));
    return single ? row(0) : Array.from({ length: rows }, (_, i) => row(i));
  }

  /** Why the bundle acts as it does on one observation, read off the graph's outputs. */
  async explain(obs) {
    const { tensor, single } = this.batch(obs);
    if (!single) throw new InputError("explain takes one observation; call it per state, or use run() for a batch");
    const out = await this.session.run({ obs: tensor }, OUTPUTS);
    const similarities = Array.from(out.similarities.data);
    const contributions = Array.from(out.contributions.data);
    const argmax = (indices, score) => indices.reduce((best, i) => (score(i) > score(best) ? i : best));
    const own = (a) => this.prototypes.filter((p) => p.action === a).map((p) => p.index);
    let action, deciding, actionName;
    if (this.discrete) {
      action = numbers(out.action.data)[0];
      deciding = [this.prototypes[argmax(own(action - this.start), (i) => contributions[i])]];
      actionName = this.actionNames[action - this.start];
    } else {
      action = Float32Array.from(out.action.data);
      deciding = this.actionNames.map((_, a) => this.prototypes[argmax(own(a), (i) => Math.abs(contributions[i]))]);
      actionName = this.actionNames.join(", ");
    }
    const familiarity = out.familiarity.data[0];
    return {
      action, actionName, actionValues: Array.from(out.action_values.data), similarities, contributions,
      prototypes: this.prototypes, mostSimilar: this.prototypes[argmax(similarities.map((_, i) => i), (i) => similarities[i])],
      deciding, familiarity, unfamiliar: this.familiarityThreshold === null ? null : familiarity < this.familiarityThreshold,
    };
  }
}
