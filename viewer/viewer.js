// unibtf viewer: a neural material package decoded per pixel in a WebGL2 shader.
//
// Rendering is progressive: whenever the light, the camera or the shape changes, a
// preview at 1/4 resolution is decoded at once; once nothing has moved for IDLE_MS the
// full resolution is decoded in bands of rows sized to FRAME_BUDGET_MS each frame; when
// it is complete nothing is decoded again (the image is cached) until something moves,
// and exposure / tone mapping / A/B changes only re-run the cheap display pass.
//
// URL parameters: pkg (package folder URL), shape (0 plane, 1 sphere, 2 cylinder),
// tiling, ab (1 = A/B on), abmode (1 reference, 2 heat map), light (theta,phi in degrees), exposure (EV; default: the
// package's display.exposure_ev), res (WxH: fixed render size).
// window.viewerState = {loaded, error, refined, frames, decodeMs} is for tests.

import { PackageError, fileMapSource, loadPackage, rootAtManifest, urlSource } from "./package.js";
import { readZip } from "./zip.js";
import {
  FULLSCREEN_VS, bindSampler, createContext, createFloatTexture, createLatentTexture,
  createProgram, createTarget, createWeightTexture, deleteTarget,
} from "./gl.js";
import { DISPLAY_FS, decodeShader } from "./shaders.js";

const IDLE_MS = 120;
const FRAME_BUDGET_MS = 30;
const PREVIEW_DIVISOR = 4;
const syncPixel = new Float32Array(4);

const $ = (id) => document.getElementById(id);
const canvas = $("canvas");
const query = new URLSearchParams(window.location.search);

window.viewerState = { loaded: false, error: null, refined: false, frames: 0, decodeMs: null };

const view = {
  shape: parseInt(query.get("shape") ?? "1", 10),
  tiling: parseFloat(query.get("tiling") ?? "2"),
  precision: "f32",
  intensity: 1.0,
  exposure: 0.0,
  tonemap: 2,
  light: directionFromDegrees(...(query.get("light") ?? "35,40").split(",").map(Number)),
  azimuth: -1.9, elevation: 0.55, distance: 3.6,
  ab: query.get("ab") === "1",
  abMode: query.get("abmode") === "2" ? 2 : 1, refIndex: 0, split: 0.5, heatScale: 0.25,
};

let gl = null;
let material = null;   // {pkg, decode, display, latents, weights, refs: [texture]}
const render = {
  low: null, high: null, highRows: 0, haveLow: false, rowsPerBand: 8,
  sceneDirty: false, displayDirty: false, lastChange: 0, fixed: parseRes(query.get("res")),
  previewMs: 0, previewSize: "", fullMs: null, fullSize: "", refineStart: null, phase: "",
};

function parseRes(s) {
  if (!s) return null;
  const m = /^(\d+)x(\d+)$/.exec(s);
  return m ? [parseInt(m[1], 10), parseInt(m[2], 10)] : null;
}

function directionFromDegrees(thetaDeg, phiDeg) {
  const t = (thetaDeg * Math.PI) / 180, p = (phiDeg * Math.PI) / 180;
  return [Math.sin(t) * Math.cos(p), Math.sin(t) * Math.sin(p), Math.cos(t)];
}

function degrees(d) {
  const theta = (Math.acos(Math.min(1, Math.max(-1, d[2]))) * 180) / Math.PI;
  let phi = (Math.atan2(d[1], d[0]) * 180) / Math.PI;
  if (phi < 0) phi += 360;
  return [theta, phi];
}

// ------------------------------------------------------------------ errors / status
function showError(message) {
  const box = $("error");
  box.textContent = `Cannot show this package: ${message}`;
  box.hidden = false;
  window.viewerState.error = message;
  $("frame-time").textContent = "error";
}

function clearError() {
  $("error").hidden = true;
  $("error").textContent = "";
  window.viewerState.error = null;
}

function setStatus(text) { $("status").textContent = text; }

// ------------------------------------------------------------------ loading
async function openSource(source) {
  clearError();
  setStatus(`loading ${source.label}`);
  window.viewerState.loaded = false;
  try {
    const pkg = await loadPackage(source);
    installMaterial(pkg);
    window.viewerState.loaded = true;
    setStatus("");
  } catch (e) {
    material = null;
    showError(e && e.message ? e.message : String(e));
    setStatus("");
  }
}

function installMaterial(pkg) {
  if (!gl) gl = createContext(canvas);
  const decode = createProgram(gl, FULLSCREEN_VS, decodeShader(pkg.glsl), "decoder shader");
  const display = createProgram(gl, FULLSCREEN_VS, DISPLAY_FS, "display shader");
  const { width: W, height: H } = pkg.manifest;
  const refs = pkg.references.map((r) => createFloatTexture(gl, W, H, 3, r.image));
  material = {
    pkg, decode, display, refs,
    latents: createLatentTexture(gl, pkg, view.precision),
    weights: createWeightTexture(gl, pkg),
    dummyRef: createFloatTexture(gl, 1, 1, 3, new Float32Array(3)),
  };
  $("pkg-name").textContent = `${pkg.manifest.name}: ${W} x ${H} texels, k = ${pkg.manifest.latent_size}, ` +
    `${pkg.latents.format} latents${pkg.latentUpload ? ` (${pkg.latentUpload})` : ""}`;
  const select = $("ref-pair");
  select.innerHTML = "";
  pkg.references.forEach((r, i) => {
    const [tl, pl] = degrees(r.light), [tv, pv] = degrees(r.view);
    const o = document.createElement("option");
    o.value = String(i);
    o.textContent = `light ${tl.toFixed(0)}/${pl.toFixed(0)}, view ${tv.toFixed(0)}/${pv.toFixed(0)}`;
    select.appendChild(o);
  });
  $("ab").disabled = pkg.references.length === 0;
  if (pkg.references.length === 0) view.ab = false;
  $("ab").checked = view.ab;
  $("ab-mode").value = String(view.abMode);
  view.refIndex = 0;
  const ev = query.has("exposure") ? parseFloat(query.get("exposure"))
    : (pkg.manifest.display && Number.isFinite(pkg.manifest.display.exposure_ev)
      ? pkg.manifest.display.exposure_ev : 0);
  view.exposure = ev;
  $("exposure").value = String(ev);
  $("exposure-out").textContent = ev.toFixed(1);
  sceneChanged();
}

async function filesFromDrop(items) {
  const files = new Map();
  const walk = async (entry, prefix) => {
    if (entry.isFile) {
      const file = await new Promise((ok, fail) => entry.file(ok, fail));
      files.set(prefix + entry.name, file);
    } else if (entry.isDirectory) {
      const reader = entry.createReader();
      for (;;) {
        const batch = await new Promise((ok, fail) => reader.readEntries(ok, fail));
        if (batch.length === 0) break;
        for (const child of batch) await walk(child, `${prefix}${entry.name}/`);
      }
    }
  };
  const entries = Array.from(items).map((it) => it.webkitGetAsEntry && it.webkitGetAsEntry())
    .filter(Boolean);
  for (const entry of entries) await walk(entry, "");
  return files;
}

async function openFiles(fileList, label) {
  try {
    let files = fileList;
    if (files.size === 1) {
      const [name, blob] = [...files][0];
      if (name.toLowerCase().endsWith(".zip")) files = await readZip(await blob.arrayBuffer(), name);
    }
    await openSource(fileMapSource(rootAtManifest(files), label));
  } catch (e) {
    showError(e && e.message ? e.message : String(e));
  }
}

// ------------------------------------------------------------------ rendering
function sceneChanged() {
  render.sceneDirty = true;
  render.lastChange = performance.now();
}

function flatMode() { return view.ab && material && material.refs.length > 0; }

function targetSizes() {
  if (flatMode()) {
    const { width: W, height: H } = material.pkg.manifest;
    return [W, H];
  }
  return [canvas.width, canvas.height];
}

function resizeCanvas() {
  let w, h;
  if (render.fixed) {
    [w, h] = render.fixed;
    canvas.style.objectFit = "contain";
  }
  else {
    const dpr = Math.min(window.devicePixelRatio || 1, 1.5);
    w = Math.max(1, Math.round(canvas.clientWidth * dpr));
    h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  }
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w;
    canvas.height = h;
    sceneChanged();
  }
}

function ensureTargets() {
  const [w, h] = targetSizes();
  const lw = Math.max(1, Math.ceil(w / PREVIEW_DIVISOR)), lh = Math.max(1, Math.ceil(h / PREVIEW_DIVISOR));
  if (!render.high || render.high.width !== w || render.high.height !== h) {
    deleteTarget(gl, render.high);
    render.high = createTarget(gl, w, h, "RGBA32F", "NEAREST");
  }
  if (!render.low || render.low.width !== lw || render.low.height !== lh) {
    deleteTarget(gl, render.low);
    render.low = createTarget(gl, lw, lh, "RGBA16F", "LINEAR");
  }
}

function cameraUniforms(prog) {
  const ce = Math.cos(view.elevation), se = Math.sin(view.elevation);
  const pos = [view.distance * ce * Math.cos(view.azimuth), view.distance * ce * Math.sin(view.azimuth),
    view.distance * se];
  const len = Math.hypot(...pos);
  const back = pos.map((c) => c / len);
  let right = [-back[1], back[0], 0]; // cross((0,0,1), back)
  const rl = Math.hypot(...right) || 1;
  right = right.map((c) => c / rl);
  const up = [back[1] * right[2] - back[2] * right[1], back[2] * right[0] - back[0] * right[2],
    back[0] * right[1] - back[1] * right[0]];
  gl.uniform3fv(prog.uniform("u_camPos"), pos);
  gl.uniformMatrix3fv(prog.uniform("u_camBasis"), false, [...right, ...up, ...back]);
  gl.uniform1f(prog.uniform("u_tanHalfFov"), Math.tan((20 * Math.PI) / 180));
}

/** Decode into `target`, rows [row0, row0 + rows) (all when rows is undefined). */
function decodePass(target, row0 = 0, rows = undefined) {
  const prog = material.decode;
  gl.useProgram(prog.program);
  gl.bindFramebuffer(gl.FRAMEBUFFER, target.framebuffer);
  gl.viewport(0, 0, target.width, target.height);
  bindSampler(gl, prog, "u_latents", 0, gl.TEXTURE_2D_ARRAY, material.latents);
  bindSampler(gl, prog, "unibtf_weights", 1, gl.TEXTURE_2D, material.weights);
  gl.uniform2f(prog.uniform("u_resolution"), target.width, target.height);
  const flat = flatMode();
  gl.uniform1i(prog.uniform("u_mode"), flat ? 3 : view.shape);
  cameraUniforms(prog);
  gl.uniform3fv(prog.uniform("u_light"), view.light);
  gl.uniform1f(prog.uniform("u_lightIntensity"), view.intensity);
  gl.uniform1f(prog.uniform("u_tiling"), view.tiling);
  if (flat) {
    const ref = material.pkg.references[view.refIndex];
    gl.uniform3fv(prog.uniform("u_flatLight"), ref.light);
    gl.uniform3fv(prog.uniform("u_flatView"), ref.view);
  }
  if (rows !== undefined) {
    gl.enable(gl.SCISSOR_TEST);
    gl.scissor(0, row0, target.width, rows);
  }
  const t0 = performance.now();
  gl.drawArrays(gl.TRIANGLES, 0, 3);
  // Reading one texel back waits for the pass (gl.finish does not in Chromium): honest
  // timing, and a slow GPU does not queue up frames.
  gl.readPixels(0, row0, 1, 1, gl.RGBA, gl.FLOAT, syncPixel);
  const ms = performance.now() - t0;
  gl.disable(gl.SCISSOR_TEST);
  return ms;
}

function displayPass() {
  const prog = material.display;
  gl.useProgram(prog.program);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  gl.viewport(0, 0, canvas.width, canvas.height);
  bindSampler(gl, prog, "u_low", 0, gl.TEXTURE_2D, render.low.texture);
  bindSampler(gl, prog, "u_high", 1, gl.TEXTURE_2D, render.high.texture);
  const flat = flatMode();
  const ref = flat ? material.refs[view.refIndex] : material.dummyRef;
  bindSampler(gl, prog, "u_ref", 2, gl.TEXTURE_2D, ref);
  gl.uniform1f(prog.uniform("u_highRows"), render.highRows);
  gl.uniform1i(prog.uniform("u_haveLow"), render.haveLow ? 1 : 0);
  gl.uniform2f(prog.uniform("u_canvas"), canvas.width, canvas.height);
  gl.uniform1f(prog.uniform("u_exposure"), Math.pow(2, view.exposure));
  gl.uniform1i(prog.uniform("u_tonemap"), view.tonemap);
  gl.uniform1i(prog.uniform("u_flat"), flat ? 1 : 0);
  if (flat) {
    const { width: W, height: H } = material.pkg.manifest;
    const s = Math.min(canvas.width / W, canvas.height / H);
    const w = W * s, h = H * s;
    gl.uniform4f(prog.uniform("u_rect"), (canvas.width - w) / 2, (canvas.height - h) / 2, w, h);
  }
  gl.uniform1i(prog.uniform("u_ab"), flat ? view.abMode : 0);
  gl.uniform1f(prog.uniform("u_split"), view.split);
  gl.uniform1f(prog.uniform("u_heatScale"), view.heatScale);
  gl.drawArrays(gl.TRIANGLES, 0, 3);
}

/** Error of the decoded flat image against the reference, once it is complete. */
function abStatistics() {
  const { width: W, height: H } = material.pkg.manifest;
  const out = new Float32Array(W * H * 4);
  gl.bindFramebuffer(gl.FRAMEBUFFER, render.high.framebuffer);
  gl.readPixels(0, 0, W, H, gl.RGBA, gl.FLOAT, out);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  const ref = material.pkg.references[view.refIndex].image;
  let se = 0, peak = 0;
  for (let y = 0; y < H; ++y) {
    const refRow = (H - 1 - y) * W; // reference row 0 = top, framebuffer row 0 = bottom
    for (let x = 0; x < W; ++x) {
      for (let c = 0; c < 3; ++c) {
        const r = ref[(refRow + x) * 3 + c];
        const d = out[(y * W + x) * 4 + c] - r;
        se += d * d;
        peak = Math.max(peak, r);
      }
    }
  }
  const mse = se / (W * H * 3);
  const psnr = 10 * Math.log10((peak * peak) / Math.max(mse, 1e-30));
  $("ab-stats").textContent = `decode vs reference: PSNR ${psnr.toFixed(2)} dB (peak ${peak.toFixed(3)}), RMSE ${Math.sqrt(mse).toExponential(2)}`;
  window.viewerState.abPsnr = psnr;
}

function frame(now) {
  requestAnimationFrame(frame);
  if (!material) return;
  try {
    resizeCanvas();
    ensureTargets();
    if (render.sceneDirty) {
      render.sceneDirty = false;
      render.previewMs = decodePass(render.low);
      render.previewSize = `${render.low.width}x${render.low.height}`;
      render.refineStart = null;
      render.haveLow = true;
      render.highRows = 0;
      render.phase = `preview 1/${PREVIEW_DIVISOR}`;
      render.displayDirty = true;
      window.viewerState.refined = false;
      $("ab-stats").textContent = "";
    } else if (render.highRows < render.high.height && now - render.lastChange > IDLE_MS) {
      if (render.refineStart === null) render.refineStart = performance.now();
      const rows = Math.min(render.rowsPerBand, render.high.height - render.highRows);
      const ms = decodePass(render.high, render.highRows, rows);
      render.highRows += rows;
      render.rowsPerBand = Math.max(1, Math.min(render.high.height,
        Math.round((rows * FRAME_BUDGET_MS) / Math.max(ms, 1e-3))));
      render.displayDirty = true;
      if (render.highRows >= render.high.height) {
        render.fullMs = performance.now() - render.refineStart;
        render.fullSize = `${render.high.width}x${render.high.height}`;
        render.phase = `cached (full ${render.fullSize} took ${render.fullMs.toFixed(0)} ms)`;
        window.viewerState.refined = true;
        if (flatMode()) abStatistics();
      } else {
        render.phase = `refining ${Math.round((100 * render.highRows) / render.high.height)}%`;
      }
    }
    if (render.displayDirty) {
      render.displayDirty = false;
      displayPass();
      window.viewerState.frames += 1;
      window.viewerState.decodeMs = render.previewMs;
      window.viewerState.fullMs = render.fullMs;
      $("frame-time").textContent =
        `preview ${render.previewSize}: ${render.previewMs.toFixed(1)} ms | ${render.phase}`;
    }
  } catch (e) {
    material = null;
    showError(e && e.message ? e.message : String(e));
  }
}

// ------------------------------------------------------------------ light widget
const widget = $("light-widget");
function drawWidget() {
  const c = widget.getContext("2d");
  const W = widget.width, R = W / 2 - 8, cx = W / 2, cy = W / 2;
  c.clearRect(0, 0, W, W);
  c.fillStyle = "#16181b";
  c.beginPath(); c.arc(cx, cy, R, 0, 2 * Math.PI); c.fill();
  c.strokeStyle = "#4a4f57";
  for (const deg of [30, 60]) {
    c.beginPath(); c.arc(cx, cy, R * Math.sin((deg * Math.PI) / 180), 0, 2 * Math.PI); c.stroke();
  }
  c.beginPath(); c.moveTo(cx - R, cy); c.lineTo(cx + R, cy); c.moveTo(cx, cy - R); c.lineTo(cx, cy + R); c.stroke();
  c.strokeStyle = "#8b9099";
  c.beginPath(); c.arc(cx, cy, R, 0, 2 * Math.PI); c.stroke();
  const ref = flatMode() ? material.pkg.references[view.refIndex] : null;
  const d = ref ? ref.light : view.light;
  c.fillStyle = ref ? "#888" : "#ffd34d";
  c.beginPath(); c.arc(cx + d[0] * R, cy - d[1] * R, 6, 0, 2 * Math.PI); c.fill();
  const [t, p] = degrees(d);
  $("light-out").textContent = `theta ${t.toFixed(1)} deg, phi ${p.toFixed(1)} deg` +
    (ref ? " (the reference pair's light)" : "");
}

function lightFromWidget(event) {
  const rect = widget.getBoundingClientRect();
  const R = widget.width / 2 - 8;
  let x = (event.clientX - rect.left - rect.width / 2) / (R * rect.width / widget.width);
  let y = -(event.clientY - rect.top - rect.height / 2) / (R * rect.height / widget.height);
  const r = Math.hypot(x, y);
  if (r > 0.995) { x *= 0.995 / r; y *= 0.995 / r; }
  view.light = [x, y, Math.sqrt(Math.max(0, 1 - x * x - y * y))];
  drawWidget();
  if (!flatMode()) sceneChanged();
}

function dragger(element, onMove) {
  let active = false;
  element.addEventListener("pointerdown", (e) => { active = true; element.setPointerCapture(e.pointerId); onMove(e, true); });
  element.addEventListener("pointermove", (e) => { if (active) onMove(e, false); });
  element.addEventListener("pointerup", () => { active = false; });
  element.addEventListener("pointercancel", () => { active = false; });
}

// ------------------------------------------------------------------ UI wiring
function wire() {
  dragger(widget, (e) => lightFromWidget(e));
  let last = null;
  dragger(canvas, (e, first) => {
    if (!first && last && !flatMode()) {
      view.azimuth -= (e.clientX - last[0]) * 0.01;
      view.elevation = Math.min(1.5, Math.max(0.05, view.elevation + (e.clientY - last[1]) * 0.01));
      sceneChanged();
    }
    last = [e.clientX, e.clientY];
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    view.distance = Math.min(12, Math.max(1.6, view.distance * Math.exp(e.deltaY * 0.001)));
    if (!flatMode()) sceneChanged();
  }, { passive: false });

  const bind = (id, event, apply, outId) => {
    const el = $(id);
    el.addEventListener(event, () => {
      apply(el);
      if (outId) $(outId).textContent = el.value;
    });
  };
  const redisplay = () => { render.displayDirty = true; };
  $("shape").value = String(view.shape);
  $("tiling").value = String(view.tiling);
  $("tiling-out").textContent = String(view.tiling);
  bind("shape", "change", (el) => { view.shape = parseInt(el.value, 10); sceneChanged(); });
  bind("tiling", "input", (el) => { view.tiling = parseFloat(el.value); sceneChanged(); }, "tiling-out");
  bind("intensity", "input", (el) => { view.intensity = parseFloat(el.value); sceneChanged(); });
  bind("exposure", "input", (el) => { view.exposure = parseFloat(el.value); redisplay(); }, "exposure-out");
  bind("tonemap", "change", (el) => { view.tonemap = parseInt(el.value, 10); redisplay(); });
  bind("precision", "change", (el) => {
    view.precision = el.value;
    if (material) {
      gl.deleteTexture(material.latents);
      material.latents = createLatentTexture(gl, material.pkg, view.precision);
      sceneChanged();
    }
  });
  bind("ab", "change", (el) => { view.ab = el.checked; drawWidget(); sceneChanged(); });
  bind("ref-pair", "change", (el) => { view.refIndex = parseInt(el.value, 10); drawWidget(); sceneChanged(); });
  bind("ab-mode", "change", (el) => { view.abMode = parseInt(el.value, 10); redisplay(); });
  bind("split", "input", (el) => { view.split = parseFloat(el.value); redisplay(); });
  bind("heat-scale", "input", (el) => { view.heatScale = parseFloat(el.value); redisplay(); }, "heat-out");

  $("pkg-load").addEventListener("click", () => {
    const url = $("pkg-url").value.trim();
    if (url) openSource(urlSource(url));
  });
  $("pkg-files").addEventListener("change", (e) => {
    const files = new Map();
    for (const f of e.target.files) files.set(f.webkitRelativePath || f.name, f);
    openFiles(files, `${files.size} selected files`);
  });
  const hint = $("drop-hint");
  window.addEventListener("dragover", (e) => { e.preventDefault(); hint.hidden = false; });
  window.addEventListener("dragleave", (e) => { if (e.target === hint || !e.relatedTarget) hint.hidden = true; });
  window.addEventListener("drop", async (e) => {
    e.preventDefault();
    hint.hidden = true;
    const files = await filesFromDrop(e.dataTransfer.items);
    if (files.size === 0) for (const f of e.dataTransfer.files) files.set(f.name, f);
    openFiles(files, "dropped files");
  });
  window.addEventListener("resize", () => sceneChanged());
}

function main() {
  wire();
  drawWidget();
  try {
    gl = createContext(canvas);
  } catch (e) {
    showError(e.message);
    return;
  }
  const pkg = query.get("pkg");
  if (pkg) {
    $("pkg-url").value = pkg;
    openSource(urlSource(pkg)).then(drawWidget);
  }
  requestAnimationFrame(frame);
}

window.addEventListener("unhandledrejection", (e) => {
  const reason = e.reason;
  showError(reason instanceof PackageError || (reason && reason.message) ? reason.message : String(reason));
});

main();
