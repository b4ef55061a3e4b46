// Run a Python script under real MicroPython (WebAssembly port, npm package
// @micropython/micropython-webassembly-pyscript) with the firmware's modules importable.
// usage: node micropython_runner.mjs <node_modules dir> <firmware dir> <script.py>
import { readFileSync, readdirSync } from "node:fs";
import { join } from "node:path";
import { pathToFileURL } from "node:url";

const [nodeModules, firmwareDir, script] = process.argv.slice(2);
const mod = await import(pathToFileURL(join(nodeModules, "@micropython/micropython-webassembly-pyscript/micropython.mjs")).href);
const out = [];
const mp = await mod.loadMicroPython({ heapsize: 4 * 1024 * 1024, stdout: (l) => out.push(l), stderr: (l) => out.push(l) });
mp.FS.mkdir("/fw");
for (const name of readdirSync(firmwareDir)) {
  if (name.endsWith(".py") && name !== "main.py" && name !== "__init__.py") {
    mp.FS.writeFile("/fw/" + name, readFileSync(join(firmwareDir, name), "utf8"));
  }
}
let code = 0;
try {
  mp.runPython("import sys\nsys.path.insert(0, '/fw')\n" + readFileSync(script, "utf8"));
} catch (err) {
  out.push("UNCAUGHT " + String(err));
  code = 1;
}
process.stdout.write(out.join("\n") + "\n");
process.exit(code);
