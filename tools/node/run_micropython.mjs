// Runs a script under the real MicroPython interpreter (WebAssembly build) inside Node.js.
// Usage: node run_micropython.mjs [--heap BYTES] [--mount LOCAL_DIR=/mp/dir]... SCRIPT.py
// Files under each LOCAL_DIR are copied into MicroPython's in-memory filesystem; "/lib" is on sys.path.
// Script stdout goes to stdout byte for byte; an uncaught Python exception is printed to stderr, exit 1.
import fs from "node:fs";
import path from "node:path";
import { loadMicroPython } from "@micropython/micropython-webassembly-pyscript";

const args = process.argv.slice(2);
const mounts = [];
let heap = 4 * 1024 * 1024;
let script = null;
for (let i = 0; i < args.length; i++) {
  if (args[i] === "--mount") mounts.push(args[++i]);
  else if (args[i] === "--heap") heap = parseInt(args[++i], 10);
  else script = args[i];
}
if (!script) {
  console.error("usage: run_micropython.mjs [--heap N] [--mount LOCAL=/dir]... SCRIPT.py");
  process.exit(2);
}

const out = [];
const mp = await loadMicroPython({
  heapsize: heap,
  linebuffer: false,
  stdout: (bytes) => out.push(Buffer.from(bytes)),
  stderr: (bytes) => process.stderr.write(Buffer.from(bytes)),
});

function mkdirs(dir) {
  let cur = "";
  for (const part of dir.split("/").filter(Boolean)) {
    cur += "/" + part;
    try { mp.FS.mkdir(cur); } catch (e) { /* exists */ }
  }
}

function copyTree(local, remote) {
  mkdirs(remote);
  for (const entry of fs.readdirSync(local, { withFileTypes: true })) {
    const src = path.join(local, entry.name);
    const dst = remote + "/" + entry.name;
    if (entry.isDirectory()) {
      if (entry.name !== "__pycache__") copyTree(src, dst);
    } else if (entry.name.endsWith(".py") || entry.name.endsWith(".mpy") || entry.name.endsWith(".json")) {
      mp.FS.writeFile(dst, fs.readFileSync(src));
    }
  }
}

mkdirs("/lib");
for (const m of mounts) {
  const eq = m.indexOf("=");
  copyTree(m.slice(0, eq), m.slice(eq + 1));
}

let code = 0;
try {
  mp.runPython("import sys\nif '/lib' not in sys.path: sys.path.append('/lib')\n");
  mp.runPython(fs.readFileSync(script, "utf8"));
} catch (e) {
  process.stderr.write(String(e && e.message ? e.message : e) + "\n");
  code = 1;
}
process.stdout.write(Buffer.concat(out), () => process.exit(code));
