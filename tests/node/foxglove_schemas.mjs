// Prints Foxglove's published JSON schemas (@foxglove/schemas, pinned in package-lock.json) for
// the names given (e.g. FrameTransforms CompressedImage Log), as one JSON object by name.
import schemas from "@foxglove/schemas/jsonschema.js";

const out = {};
for (const name of process.argv.slice(2)) {
  if (!(name in schemas)) {
    process.stderr.write(`no Foxglove schema ${name}\n`);
    process.exit(1);
  }
  out[name] = schemas[name];
}
process.stdout.write(JSON.stringify(out) + "\n");
