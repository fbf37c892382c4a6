// three.js in a real browser: headless Chromium (Debian's `chromium`, software WebGL) loads a GLB
// with GLTFLoader, plays its first animation with an AnimationMixer, and reports what a viewer shows.
// Usage: node tools/three_check.mjs FILE.glb T1,T2,...   (needs `npm install` in tools/)
// Prints JSON: {names, influences: [[...] per time], face: {coverage, luminance}, error}
//   names       the morph target names in the mesh's order (morphTargetDictionary)
//   influences  the mesh's morphTargetInfluences after mixer.setTime(t), for each t
//   face        the rendered frame at the first time: the share of pixels that are not the background,
//               and their mean luminance (0-255) under ambient and hemisphere light without an
//               environment map, where glTF's default (metallic) material renders near 0
import { createServer } from "node:http";
import { readFileSync, existsSync } from "node:fs";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import puppeteer from "puppeteer-core";

const here = dirname(fileURLToPath(import.meta.url));
const [glbPath, timesArg = "0"] = process.argv.slice(2);
const times = timesArg.split(",").map(Number);
const chromium = process.env.FACEMORPH_CHROMIUM
  || ["/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome"].find(existsSync);
if (!chromium) {
  console.log(JSON.stringify({ error: "no Chromium: install Debian's chromium (scripts/install_system_packages.sh)" }));
  process.exit(2);
}

const page = `<!doctype html><html><body style="margin:0;background:#fff">
<script type="importmap">{"imports": {"three": "/node_modules/three/build/three.module.js",
  "three/addons/": "/node_modules/three/examples/jsm/"}}</script>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
window.run = async (times) => {
  const gltf = await new GLTFLoader().loadAsync("/model.glb");
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xffffff);
  scene.add(gltf.scene);
  // a minimal viewer's lights, and no environment map: ambient and sky light reach only a surface's
  // diffuse part, so a metal (glTF's default material) gets none and renders black
  scene.add(new THREE.AmbientLight(0xffffff, 1.0));
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 1.5));
  let mesh = null;
  gltf.scene.traverse((o) => { if (o.isMesh && !mesh) mesh = o; });
  const mixer = new THREE.AnimationMixer(gltf.scene);
  if (gltf.animations.length) {  // played once and held at its end, so the last frame reads as itself
    const action = mixer.clipAction(gltf.animations[0]);
    action.setLoop(THREE.LoopOnce);
    action.clampWhenFinished = true;
    action.play();
  }
  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setSize(320, 240);
  document.body.appendChild(renderer.domElement);
  const camera = new THREE.PerspectiveCamera(30, 320 / 240, 0.01, 100);
  const out = { names: Object.keys(mesh.morphTargetDictionary || {}).sort(
    (a, b) => mesh.morphTargetDictionary[a] - mesh.morphTargetDictionary[b]), influences: [] };
  for (const [i, t] of times.entries()) {
    mixer.setTime(t);
    out.influences.push(Array.from(mesh.morphTargetInfluences || []));
    if (i === 0) {
      const box = new THREE.Box3().setFromObject(mesh);
      const centre = box.getCenter(new THREE.Vector3());
      const size = box.getSize(new THREE.Vector3()).length();
      camera.position.copy(centre).add(new THREE.Vector3(0, 0, size * 1.8));
      camera.lookAt(centre);
      renderer.render(scene, camera);
      const gl = renderer.getContext();
      const px = new Uint8Array(320 * 240 * 4);
      gl.readPixels(0, 0, 320, 240, gl.RGBA, gl.UNSIGNED_BYTE, px);
      let n = 0, lum = 0;
      for (let p = 0; p < px.length; p += 4) {
        const [r, g, b] = [px[p], px[p + 1], px[p + 2]];
        if (r + g + b < 750) { n += 1; lum += 0.2126 * r + 0.7152 * g + 0.0722 * b; }
      }
      out.face = { coverage: n / (320 * 240), luminance: n ? lum / n : 0 };
    }
  }
  return out;
};
window.ready = true;
</script></body></html>`;

const types = { ".js": "text/javascript", ".mjs": "text/javascript", ".glb": "model/gltf-binary" };
const server = createServer((req, res) => {
  const url = decodeURIComponent(req.url.split("?")[0]);
  let file = null;
  if (url === "/") { res.writeHead(200, { "content-type": "text/html" }); res.end(page); return; }
  if (url === "/model.glb") file = resolve(glbPath);
  else if (url.startsWith("/node_modules/")) file = join(here, url);
  if (!file || !existsSync(file)) { res.writeHead(404); res.end(); return; }
  const ext = file.slice(file.lastIndexOf("."));
  res.writeHead(200, { "content-type": types[ext] || "application/octet-stream" });
  res.end(readFileSync(file));
}).listen(0, "127.0.0.1");
await new Promise((ok) => server.once("listening", ok));

const browser = await puppeteer.launch({
  executablePath: chromium,
  headless: true,
  args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
});
let result;
try {
  const tab = await browser.newPage();
  const logs = [];
  tab.on("pageerror", (e) => logs.push(String(e)));
  await tab.goto(`http://127.0.0.1:${server.address().port}/`);
  await tab.waitForFunction("window.ready === true", { timeout: 60000 });
  result = await tab.evaluate((t) => window.run(t), times);
  if (logs.length) result.page_errors = logs;
} catch (e) {
  result = { error: String(e) };
} finally {
  await browser.close();
  server.close();
}
console.log(JSON.stringify(result));
process.exit(result.error ? 1 : 0);
