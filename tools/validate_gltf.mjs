// Run the Khronos glTF-Validator on one .glb/.gltf file and print its report as JSON on stdout.
// Usage: node tools/validate_gltf.mjs FILE   (the validator lives in tools/node: see tests/test_gltf.py)
// Exit status: 0 when the report has no errors, 1 when it has, 2 when the file could not be validated.
import { readFile } from 'node:fs/promises';
import { createRequire } from 'node:module';
import path from 'node:path';

const require = createRequire(new URL('./node/package.json', import.meta.url));
const validator = require('gltf-validator');

const file = process.argv[2];
if (!file) {
  console.error('usage: node tools/validate_gltf.mjs FILE.glb|FILE.gltf');
  process.exit(2);
}
try {
  const bytes = await readFile(file);
  const report = await validator.validateBytes(new Uint8Array(bytes), {
    uri: path.basename(file),
    maxIssues: 0,  // report every issue
    externalResourceFunction: (uri) =>
      readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
  });
  console.log(JSON.stringify(report, null, 1));
  process.exit(report.issues.numErrors > 0 ? 1 : 0);
} catch (err) {
  console.error(`validate_gltf: ${file}: ${err}`);
  process.exit(2);
}
