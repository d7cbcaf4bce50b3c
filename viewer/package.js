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

/**
 * Load and validate a package. Returns
 * {label, manifest, latentsF32: Float32Array [L][H][W][4], latentsF16: Uint16Array,
 *  weights: Float32Array (RGBA32F texture data), glsl: string,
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
  const texels = L * H * W * 4;
  const [f32, f16, tex, glslBytes, dec] = await Promise.all([
    getChecked(source, manifest, "latents_f32.bin", texels * 4),
    getChecked(source, manifest, "latents_f16.bin", texels * 2),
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
    latentsF32: floats(f32),
    latentsF16: new Uint16Array(f16.buffer, f16.byteOffset, f16.byteLength / 2),
    weights: floats(tex),
    glsl: new TextDecoder().decode(glslBytes),
    references,
  };
}
