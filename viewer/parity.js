// Parity page: decode fixed inputs with the generated GLSL and expose the floats.
//
// URL parameters: pkg (package folder URL), inputs (URL of float32 [n][12]: u, v, 0, 0,
// light xyz, 0, view xyz, 0), width (framebuffer width; n must be a multiple),
// precision (f32 | f16 latents), output (rgb | pre), bc7 (js: decode a bc7 package's
// blocks in JavaScript even where the GPU takes BPTC). Result: window.parity =
// {done, error, width, height, upload (how the latents went to the GPU), data: base64 of
// float32 RGBA rows, row 0 = bottom = inputs 0 .. width-1}.

import { loadPackage, urlSource } from "./package.js";
import {
  FULLSCREEN_VS, bindSampler, createContext, createFloatTexture, createLatentTexture,
  createProgram, createTarget, createWeightTexture,
} from "./gl.js";
import { parityShader } from "./shaders.js";

window.parity = { done: false, error: null };

function toBase64(bytes) {
  let s = "";
  for (let i = 0; i < bytes.length; i += 0x8000) {
    s += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
  }
  return btoa(s);
}

async function run() {
  const q = new URLSearchParams(window.location.search);
  const pkg = await loadPackage(urlSource(q.get("pkg")));
  const response = await fetch(q.get("inputs"));
  if (!response.ok) throw new Error(`inputs: HTTP ${response.status}`);
  const inputs = new Float32Array(await response.arrayBuffer());
  const n = inputs.length / 12;
  const width = parseInt(q.get("width") || "64", 10);
  if (!Number.isInteger(n) || n % width !== 0) throw new Error(`inputs: ${n} is not a multiple of ${width}`);
  const height = n / width;

  const canvas = document.getElementById("canvas");
  const gl = createContext(canvas);
  const prog = createProgram(gl, FULLSCREEN_VS, parityShader(pkg.glsl), "parity");
  const latents = createLatentTexture(gl, pkg, q.get("precision") || "f32",
    { bc7: q.get("bc7") });
  const weights = createWeightTexture(gl, pkg);
  const inputTex = createFloatTexture(gl, 3 * width, height, 4, inputs);
  const target = createTarget(gl, width, height, "RGBA32F");

  gl.useProgram(prog.program);
  bindSampler(gl, prog, "u_latents", 0, gl.TEXTURE_2D_ARRAY, latents);
  bindSampler(gl, prog, "unibtf_weights", 1, gl.TEXTURE_2D, weights);
  bindSampler(gl, prog, "u_inputs", 2, gl.TEXTURE_2D, inputTex);
  gl.uniform1i(prog.uniform("u_preprocessed"), q.get("output") === "pre" ? 1 : 0);
  gl.bindFramebuffer(gl.FRAMEBUFFER, target.framebuffer);
  gl.viewport(0, 0, width, height);
  const t0 = performance.now();
  gl.drawArrays(gl.TRIANGLES, 0, 3);
  const out = new Float32Array(width * height * 4);
  gl.readPixels(0, 0, width, height, gl.RGBA, gl.FLOAT, out);
  const ms = performance.now() - t0;
  window.parity = {
    done: true, error: null, width, height, ms, upload: pkg.latentUpload || pkg.latents.format,
    data: toBase64(new Uint8Array(out.buffer)),
  };
  document.getElementById("status").textContent = `done: ${n} decodes in ${ms.toFixed(1)} ms`;
}

run().catch((e) => {
  window.parity = { done: true, error: String(e.message || e) };
  document.getElementById("status").textContent = `error: ${e.message || e}`;
});
