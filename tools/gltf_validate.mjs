// Khronos glTF-Validator on one file: prints the issue counts and messages as JSON.
// Usage: node tools/gltf_validate.mjs FILE.glb   (needs `npm install` in tools/)
import { readFileSync } from "node:fs";
import validator from "gltf-validator";

const path = process.argv[2];
const report = await validator.validateBytes(new Uint8Array(readFileSync(path)), { maxIssues: 50 });
const issues = report.issues;
console.log(JSON.stringify({
  numErrors: issues.numErrors,
  numWarnings: issues.numWarnings,
  numInfos: issues.numInfos,
  messages: issues.messages.map((m) => `${m.severity} ${m.code} ${m.pointer ?? ""}: ${m.message}`),
}));
