// Loading and validating a unibtf material package (see docs/viewer.md for the format).
//
// A package comes from a "source": a base URL (served folder), or a Map of dropped
// files (a folder or a zip, see zip.js). Every file is checked against the sizes the
// manifest implies and, where the browser offers SubtleCrypto, its SHA-256; any
// problem raises a PackageError whose message names the file and the problem.

export const PACKAGE_FORMAT = "unibtf-material-package";
export const PACKAGE_VERSION = 1;

export class PackageError extends Error {
  constructor(message) {
    super(message);
    this.name = "PackageError";
  }
}

/** A package served over HTTP from the folder `base` (a URL ending in '/'). */
export function urlSource(base) {
  const root = new URL(base.endsWith("/") ? base : base + "/", window.location.href);
  return {
    label: root.href,
    async get(name) {
      let response;
      try {
        response = await fetch(new URL(name, root));
      } catch (e) {
        throw new PackageError(`${name}: could not fetch from ${root.href} (${e.message})`);
      }
      if (!response.ok) {
        throw new PackageError(`${name}: HTTP ${response.status} from ${root.href}`);
      }
      return new Uint8Array(await response.arrayBuffer());
    },
  };
}

/** A package from dropped files: `files` maps a path inside the package to a Blob. */
export function fileMapSource(files, label) {
  return {
    label,
    async get(name) {
      const blob = files.get(name);
      if (!blob) throw new PackageError(`${name}: missing from the dropped package (${label})`);
      return new Uint8Array(await blob.arrayBuffer());
    },
  };
}

/** Strip the folder that holds package.json from every path of a Map path -> Blob. */
export function rootAtManifest(files) {
  let prefix = null;
  for (const path of files.keys()) {
    if (path === "package.json" || path.endsWith("/package.json")) {
      const p = path.slice(0, path.length - "package.json".length);
      if (prefix === null || p.length < prefix.length) prefix = p;
    }
  }
  if (prefix === null) throw new PackageError("package.json: not found among the dropped files");
  const out = new Map();
  for (const [path, blob] of files) {
    if (path.startsWith(prefix)) out.set(path.slice(prefix.length), blob);
  }
  return out;
}

async function sha256Hex(bytes) {
  if (!(window.crypto && window.crypto.subtle)) return null;
  const digest = await window.crypto.subtle.digest("SHA-256", bytes);
  return Array.from(new Uint8Array(digest), (b) => b.toString(16).padStart(2, "0")).join("");
}

function requireKeys(obj, keys, where) {
  for (const key of keys) {
    if (!(key in obj)) throw new PackageError(`${where}: missing key "${key}"`);
  }
}

async function getChecked(source, manifest, name, expectBytes) {
  const bytes = await source.get(name);
  if (expectBytes !== undefined && bytes.byteLength !== expectBytes) {
    throw new PackageError(
      `${name}: ${bytes.byteLength} bytes, expected ${expectBytes} (truncated or corrupted)`);
  }
  const record = manifest.files[name];
  if (record && record.bytes !== undefined && record.bytes !== bytes.byteLength) {
    throw new PackageError(
      `${name}: ${bytes.byteLength} bytes, the manifest says ${record.bytes} (truncated or corrupted)`);
  }
  if (record && record.sha256) {
    const got = await sha256Hex(bytes);
    if (got !== null && got !== record.sha256) {
      throw new PackageError(`${name}: SHA-256 mismatch (corrupted)`);
    }
  }
  return bytes;
}

function floats(bytes) {
  return new Float32Array(bytes.buffer, bytes.byteOffset, bytes.byteLength / 4);
}

/** The latent storage formats (unibtf/export/latent_formats.py): file, steps per channel
 *  (null: floating point) and bytes of one RGBA layer of W x H texels. */
export const LATENT_FORMATS = {
  float32: { file: "latents_f32.bin", steps: null, layerBytes: (W, H) => W * H * 16 },
  float16: { file: "latents_f16.bin", steps: null, layerBytes: (W, H) => W * H * 8 },
  uint8: { file: "latents_u8.bin", steps: 255, layerBytes: (W, H) => W * H * 4 },
  uint4: { file: "latents_u4.bin", steps: 15, layerBytes: (W, H) => W * H * 2 },
  bc7: { file: "latents_bc7.bin", steps: 255,
    layerBytes: (W, H) => Math.ceil(W / 4) * Math.ceil(H / 4) * 16 },
};

function finiteList(v, n) {
  return Array.isArray(v) && v.length === n && v.every((c) => typeof c === "number" && Number.isFinite(c));
}

/** The latent file of a package, its layers checked against the latent_format record:
 *  {format, data: Uint8Array of the whole file, layerBytes, lo, scale (Float32Array [4L])}. */
async function loadLatents(source, manifest) {
  const { height: H, width: W, latent_layers: L } = manifest;
  const record = manifest.latent_format;
  if (record === undefined) { // a package written before latent formats: float32 layers
    const data = await getChecked(source, manifest, "latents_f32.bin", L * H * W * 16);
    return { format: "float32", data, layerBytes: H * W * 16, lo: null, scale: null };
  }
  const fmt = record && LATENT_FORMATS[record.name];
  if (!fmt) throw new PackageError(`package.json: unknown latent format "${record && record.name}"`);
  if (record.file !== fmt.file) {
    throw new PackageError(`package.json: latent_format.file must be ${fmt.file} for ${record.name}`);
  }
  const layerBytes = fmt.layerBytes(W, H);
  const data = await getChecked(source, manifest, fmt.file, L * layerBytes);
  if (!Array.isArray(record.layers) || record.layers.length !== L) {
    throw new PackageError(`package.json: latent_format must list ${L} layers`);
  }
  const lo = fmt.steps ? new Float32Array(4 * L) : null;
  const scale = fmt.steps ? new Float32Array(4 * L) : null;
  for (let i = 0; i < L; i++) {
    const r = record.layers[i];
    const where = `${fmt.file}: layer ${i} of ${L} (${record.name})`;
    if (!r || r.offset !== i * layerBytes || r.bytes !== layerBytes) {
      throw new PackageError(`${where}: record does not place it at byte ${i * layerBytes} with ${layerBytes} bytes`);
    }
    if (r.sha256) {
      const got = await sha256Hex(data.subarray(i * layerBytes, (i + 1) * layerBytes));
      if (got !== null && got !== r.sha256) throw new PackageError(`${where}: checksum mismatch (corrupted)`);
    }
    if (fmt.steps) {
      if (!finiteList(r.lo, 4) || !finiteList(r.scale, 4)) {
        throw new PackageError(`${where}: 'lo' and 'scale' must be 4 finite numbers each`);
      }
      lo.set(r.lo, 4 * i);
      scale.set(r.scale, 4 * i);
    }
  }
  return { format: record.name, data, layerBytes, lo, scale };
}

/** The weight texture with the affine ranges of quantised latents folded into the layer that
 *  takes the latent (the first; a basis decoder's: its coefficient MLP's first, or basisFold):
 *  the shader sees UNORM values v = q / steps, and W z + b with z = lo + v * scale
 *  * steps equals (W diag(scale * steps)) v + (b + W lo). Layout of unibtf/export/glsl.py:
 *  block (o, i) = 4 texels, texel r holding W[4o + r][4i .. 4i + 3]; bias after the blocks. */
export function foldLatentRanges(weights, manifest, latents) {
  if (!latents.lo) return weights;
  const steps = LATENT_FORMATS[latents.format].steps;
  const texLayers = manifest.decoder_texture.layers;
  if (manifest.decoder_kind === "basis") {
    // the latent enters the coefficient MLP's first layer (folded as below) or, with
    // c = z, the weighted sum: fold into the basis MLP's last layer (basisFold)
    const first = texLayers.findIndex((l) => l.part === "coefficients");
    if (first < 0) return basisFold(weights, manifest, latents, steps);
    return firstLayerFold(weights, texLayers[first], manifest, latents, steps);
  }
  return firstLayerFold(weights, texLayers[0], manifest, latents, steps);
}

/** W z + b of the layer that takes the latent, with z = lo + v * scale * steps. */
function firstLayerFold(weights, info, manifest, latents, steps) {
  const out = new Float32Array(weights);
  const blocksIn = info.in_padded / 4;
  const nLatent = 4 * manifest.latent_layers;
  for (let row = 0; row < info.out_padded; row++) {
    const o = row >> 2, r = row & 3;
    let shift = 0;
    for (let c = 0; c < nLatent; c++) {
      const t = 4 * (info.weight_texel + (o * blocksIn + (c >> 2)) * 4 + r) + (c & 3);
      shift += weights[t] * latents.lo[c];
      out[t] = weights[t] * (latents.scale[c] * steps);
    }
    out[4 * (info.bias_texel + o) + r] = weights[4 * (info.bias_texel + o) + r] + shift;
  }
  return out;
}

/** The basis decoder with c = z (unibtf/export/glsl.py): y = h_0 + (1 / sqrt M) sum_j z_j h_j
 *  and z_j = lo_j + v_j * scale_j * steps give h_0' = h_0 + (1 / sqrt M) sum_j lo_j h_j and
 *  h_j' = scale_j * steps * h_j; every h is linear in the basis MLP's last layer (basis
 *  function j in its rows 4j .. 4j + 2), so the fold scales and adds those rows. */
function basisFold(weights, manifest, latents, steps) {
  const M = manifest.basis_size;
  const info = manifest.decoder_texture.layers.filter((l) => l.part === "basis").pop();
  if (!(M > 0 && M <= manifest.latent_size && info.out_padded === 4 * (M + 1))) {
    throw new PackageError(`package.json: basis_size ${M} does not fit decoder_texture's basis layers`);
  }
  const out = new Float32Array(weights);
  const blocksIn = info.in_padded / 4;
  const inv = 1 / Math.sqrt(M);
  const texel = (row, col) => 4 * (info.weight_texel + ((row >> 2) * blocksIn + (col >> 2)) * 4
    + (row & 3)) + (col & 3);
  const biasAt = (row) => 4 * (info.bias_texel + (row >> 2)) + (row & 3);
  for (let c = 0; c < 3; c++) {
    for (let col = 0; col <= info.in_padded; col++) { // col === in_padded: the bias
      const at = (row) => (col < info.in_padded ? texel(row, col) : biasAt(row));
      let shift = 0;
      for (let j = 0; j < M; j++) {
        const t = at(4 * (j + 1) + c);
        shift += weights[t] * latents.lo[j];
        out[t] = weights[t] * (latents.scale[j] * steps);
      }
      out[at(c)] = weights[at(c)] + inv * shift;
    }
  }
  return out;
}

/**
 * Load and validate a package. Returns
 * {label, manifest, latents: {format, data: the latent file's bytes ([L] layers of
 *  layerBytes), layerBytes, lo, scale}, weights: Float32Array (RGBA32F texture data, the
 *  latent ranges folded in for quantised formats), glsl: string,
 *  references: [{light, view, image: Float32Array [H][W][3], pairIndex}]}.
 */
export async function loadPackage(source) {
  const manifestBytes = await source.get("package.json");
  let manifest;
  try {
    manifest = JSON.parse(new TextDecoder().decode(manifestBytes));
  } catch (e) {
    throw new PackageError(`package.json: not valid JSON (${e.message})`);
  }
  if (!manifest || typeof manifest !== "object" || manifest.format !== PACKAGE_FORMAT) {
    throw new PackageError(`package.json: not a ${PACKAGE_FORMAT} manifest`);
  }
  if (manifest.version !== PACKAGE_VERSION) {
    throw new PackageError(
      `package.json: version ${manifest.version} is not supported (this viewer reads ${PACKAGE_VERSION})`);
  }
  requireKeys(manifest, ["name", "latent_size", "height", "width", "latent_layers", "layers",
    "preprocessing", "decoder_texture", "files"], "package.json");
  const { height: H, width: W, latent_size: k, latent_layers: L } = manifest;
  if (!(H > 0 && W > 0 && k > 0 && L === Math.ceil(k / 4))) {
    throw new PackageError(`package.json: bad sizes (H ${H}, W ${W}, k ${k}, layers ${L})`);
  }
  const [latents, tex, glslBytes, dec] = await Promise.all([
    loadLatents(source, manifest),
    getChecked(source, manifest, manifest.decoder_texture.file,
      manifest.decoder_texture.width * manifest.decoder_texture.height * 16),
    getChecked(source, manifest, "decoder.glsl"),
    getChecked(source, manifest, "decoder.bin",
      4 * manifest.layers.reduce((n, l) => n + l.in * l.out + l.out, 0)),
  ]);
  void dec; // the viewer runs the GLSL; decoder.bin is checked so that a bad package is reported
  const references = [];
  for (const r of manifest.references || []) {
    const bytes = await getChecked(source, manifest, r.file, H * W * 3 * 4);
    references.push({ light: r.light, view: r.view, pairIndex: r.pair_index, image: floats(bytes) });
  }
  return {
    label: source.label,
    manifest,
    latents,
    weights: foldLatentRanges(floats(tex), manifest, latents),
    glsl: new TextDecoder().decode(glslBytes),
    references,
  };
}
