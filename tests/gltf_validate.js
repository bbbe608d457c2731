// Validate a glTF 2.0 file with Khronos' glTF-Validator (npm package gltf-validator) and print
// its report as JSON: node tests/gltf_validate.js FILE.glb
// The package is looked up in $SHAPESPACE_GLTF_VALIDATOR_DIR/node_modules (CI installs it there)
// or by node's usual search.
"use strict";
const fs = require("fs");
const path = require("path");

function loadValidator() {
  const dir = process.env.SHAPESPACE_GLTF_VALIDATOR_DIR;
  if (dir) {
    return require(path.join(path.resolve(dir), "node_modules", "gltf-validator"));
  }
  return require("gltf-validator");
}

async function main() {
  const file = process.argv[2];
  if (!file) {
    console.error("usage: node tests/gltf_validate.js FILE.glb");
    process.exit(2);
  }
  const validator = loadValidator();
  const bytes = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 1000,
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}: a GLB embeds all`)),
  });
  process.stdout.write(JSON.stringify(report, null, 1) + "\n");
}

main().catch((err) => {
  console.error(String(err && err.stack || err));
  process.exit(1);
});
