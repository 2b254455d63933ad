#!/usr/bin/env node
// node js/bin/check.mjs BUNDLE: does this runtime reproduce the bundle's test vectors? exit 0 pass, 1 fail, 2 bad input.

import { Bundle, BundleError, IntegrityError, checkVectors } from "../src/index.mjs";

const USAGE = "usage: node js/bin/check.mjs BUNDLE   (BUNDLE: the NAME.pwnet directory that `pwconvert wrap` wrote, or its URL)";

/** Exit code for an error: 2 for bad input (not a readable bundle), 1 for a bundle that fails (altered, or its graph
 * does not run in this onnxruntime). */
function refuse(error) {
  const bad = error instanceof BundleError && !(error instanceof IntegrityError);
  console.error(`${bad ? "error" : "FAIL"}: ${error instanceof BundleError ? "" : "onnxruntime: "}${error.message}`);
  return bad ? 2 : 1;
}

async function main(args) {
  if (args.length !== 1 || args[0].startsWith("-")) {
    console.error(args.includes("--help") || args.includes("-h") ? USAGE : `check.mjs: expected one BUNDLE argument.\n${USAGE}`);
    return args.includes("--help") || args.includes("-h") ? 0 : 2;
  }
  let bundle;
  try {
    bundle = await Bundle.load(args[0]);
  } catch (error) {
    return refuse(error);
  }
  let report;
  try {
    report = await checkVectors(bundle);
  } catch (error) {
    return refuse(error);
  }
  const versions = bundle.ort.env?.versions ?? {};
  for (const [name, r] of Object.entries(report.results)) {
    const detail = r.problem ?? `${r.entries - r.outside}/${r.entries} entries within tolerance, max |diff| ${r.maxDiff.toExponential(2)} (${(100 * r.used).toFixed(0)}% of tolerance)`;
    console.log(`${r.outside ? "FAIL" : "PASS"}  ${name.padEnd(14)} ${detail}`);
  }
  const runtime = versions.node ? `onnxruntime-node ${versions.node}` : `onnxruntime ${versions.common ?? "?"}`;
  console.log(`${args[0]}: ${report.passed ? "reproduces its test vectors" : "does NOT reproduce its test vectors"} (${report.states} states, ${runtime})`);
  return report.passed ? 0 : 1;
}

main(process.argv.slice(2)).then(
  (code) => process.exit(code),
  (error) => {
    console.error(`error: ${error.message}`);
    process.exit(2);
  },
);
