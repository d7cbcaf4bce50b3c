// WebGL2 plumbing shared by the viewer and the parity page: programs, float textures
// and framebuffers for a loaded material package.

import { decodeBC7 } from "./bc7.js";

export class GLError extends Error {
  constructor(message) {
    super(message);
    this.name = "GLError";
  }
}

export const FULLSCREEN_VS = `#version 300 es
// One triangle covering the viewport; no vertex buffers.
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
`;

export function createContext(canvas) {
  const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true });
  if (!gl) throw new GLError("WebGL2 is not available in this browser");
  if (!gl.getExtension("EXT_color_buffer_float")) {
    throw new GLError("EXT_color_buffer_float is missing: cannot render to float targets");
  }
  return gl;
}

function compile(gl, type, source, label) {
  const shader = gl.createShader(type);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) {
    const log = gl.getShaderInfoLog(shader);
    gl.deleteShader(shader);
    throw new GLError(`${label}: shader does not compile: ${log}`);
  }
  return shader;
}

/** Compile and link; returns {program, uniform(name) -> location}. */
export function createProgram(gl, vsSource, fsSource, label) {
  const program = gl.createProgram();
  gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, vsSource, label));
  gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, fsSource, label));
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) {
    throw new GLError(`${label}: program does not link: ${gl.getProgramInfoLog(program)}`);
  }
  const cache = new Map();
  return {
    program,
    uniform(name) {
      if (!cache.has(name)) cache.set(name, gl.getUniformLocation(program, name));
      return cache.get(name);
    },
  };
}

function nearestClamp(gl, target) {
  gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.texParameteri(target, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
  gl.texParameteri(target, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
}

/** The latent maps as a 2-D array texture of L RGBA layers (row 0 = first row = top),
 *  in the package's latent format: float32 -> RGBA32F (precision "f16": RGBA16F),
 *  float16 -> RGBA16F, uint8 / uint4 -> RGBA8 UNORM (4-bit codes widened as q * 17),
 *  bc7 -> BPTC blocks uploaded as they are (EXT_texture_compression_bptc), else (no such
 *  extension, a grid not in whole 4 x 4 blocks, or options.bc7 === "js") decoded here
 *  (bc7.js) to RGBA8. The quantised formats' ranges are folded into the weights
 *  (package.js foldLatentRanges). Sets pkg.latentUpload to what was uploaded. */
export function createLatentTexture(gl, pkg, precision, options = {}) {
  const { width: W, height: H, latent_layers: L } = pkg.manifest;
  const { format, data } = pkg.latents;
  const tex = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D_ARRAY, tex);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  if (format === "float32") {
    const values = new Float32Array(data.buffer, data.byteOffset, data.byteLength / 4);
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, precision === "f16" ? gl.RGBA16F : gl.RGBA32F,
      W, H, L, 0, gl.RGBA, gl.FLOAT, values);
  } else if (format === "float16") {
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA16F, W, H, L, 0, gl.RGBA, gl.HALF_FLOAT,
      new Uint16Array(data.buffer, data.byteOffset, data.byteLength / 2));
  } else if (format === "uint8") {
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA8, W, H, L, 0, gl.RGBA, gl.UNSIGNED_BYTE, data);
  } else if (format === "uint4") {
    const codes = new Uint8Array(data.length * 2);
    for (let j = 0; j < data.length; j++) {
      codes[2 * j] = (data[j] & 15) * 17;
      codes[2 * j + 1] = (data[j] >> 4) * 17;
    }
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA8, W, H, L, 0, gl.RGBA, gl.UNSIGNED_BYTE, codes);
  } else if (format === "bc7") {
    const ext = gl.getExtension("EXT_texture_compression_bptc");
    if (ext && W % 4 === 0 && H % 4 === 0 && options.bc7 !== "js") {
      gl.compressedTexImage3D(gl.TEXTURE_2D_ARRAY, 0, ext.COMPRESSED_RGBA_BPTC_UNORM_EXT, W, H, L,
        0, data);
      pkg.latentUpload = "bptc";
    } else { // decoded on load: one RGBA8 layer after the other
      const { layerBytes } = pkg.latents;
      const texels = new Uint8Array(L * H * W * 4);
      for (let l = 0; l < L; l++) {
        texels.set(decodeBC7(data.subarray(l * layerBytes, (l + 1) * layerBytes), W, H),
          l * H * W * 4);
      }
      gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA8, W, H, L, 0, gl.RGBA, gl.UNSIGNED_BYTE,
        texels);
      pkg.latentUpload = "bc7 decoded in JS to RGBA8";
    }
  } else {
    throw new GLError(`latent format ${format} is not supported by this viewer`);
  }
  const err = gl.getError();
  if (err !== gl.NO_ERROR) throw new GLError(`uploading the ${format} latent maps failed (GL error ${err})`);
  nearestClamp(gl, gl.TEXTURE_2D_ARRAY); // the shader filters by hand with texelFetch
  return tex;
}

/** The decoder weights (RGBA32F, layout of unibtf/export/glsl.py). */
export function createWeightTexture(gl, pkg) {
  const { width, height } = pkg.manifest.decoder_texture;
  const max = gl.getParameter(gl.MAX_TEXTURE_SIZE);
  if (width > max || height > max) {
    throw new GLError(`decoder texture ${width} x ${height} exceeds this GPU's ${max}`);
  }
  return createFloatTexture(gl, width, height, 4, pkg.weights);
}

/** An RGBA32F (channels 4) or RGB32F (3) texture from a Float32Array, nearest. */
export function createFloatTexture(gl, width, height, channels, data) {
  const tex = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, tex);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  const [internal, format] = channels === 3 ? [gl.RGB32F, gl.RGB] : [gl.RGBA32F, gl.RGBA];
  gl.texImage2D(gl.TEXTURE_2D, 0, internal, width, height, 0, format, gl.FLOAT, data);
  nearestClamp(gl, gl.TEXTURE_2D);
  return tex;
}

/** A float render target: {framebuffer, texture, width, height}. */
export function createTarget(gl, width, height, internal = "RGBA32F", filter = "NEAREST") {
  const texture = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, texture);
  gl.texStorage2D(gl.TEXTURE_2D, 1, gl[internal], width, height);
  nearestClamp(gl, gl.TEXTURE_2D);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl[filter]);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl[filter]);
  const framebuffer = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, texture, 0);
  const status = gl.checkFramebufferStatus(gl.FRAMEBUFFER);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  if (status !== gl.FRAMEBUFFER_COMPLETE) {
    throw new GLError(`a ${internal} render target is not supported here (status ${status})`);
  }
  return { framebuffer, texture, width, height };
}

export function deleteTarget(gl, target) {
  if (!target) return;
  gl.deleteFramebuffer(target.framebuffer);
  gl.deleteTexture(target.texture);
}

/** Bind a texture to a unit and point a sampler uniform at it. */
export function bindSampler(gl, prog, name, unit, target, texture) {
  gl.activeTexture(gl.TEXTURE0 + unit);
  gl.bindTexture(target, texture);
  gl.uniform1i(prog.uniform(name), unit);
}
