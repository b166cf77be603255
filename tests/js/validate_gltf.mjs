// Validate a glTF/GLB file with the Khronos glTF validator; print its JSON report on stdout.
// Usage: node validate_gltf.mjs FILE
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

const path = process.argv[2];
const data = new Uint8Array(await readFile(path));
const report = await validator.validateBytes(data, { uri: path, maxIssues: 1000 });
process.stdout.write(JSON.stringify(report, null, 1));
