// pwconvert-runtime: run a pwconvert bundle (NAME.pwnet/) in Node (onnxruntime-node) or a browser (onnxruntime-web).
export { Bundle, OUTPUTS, HASH_SCHEME, FORMAT_VERSION } from "./bundle.mjs";
export { BundleError, IntegrityError } from "./files.mjs";
export { InputError } from "./input.mjs";
export { checkVectors, readVectors } from "./vectors.mjs";
export { canonical, sha256Hex } from "./canonical.mjs";
