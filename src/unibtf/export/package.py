"""The material package: one folder that a real-time engine or the web viewer loads.

`export_material` writes it (atomically: the folder appears whole or not at all) and
`load_material_package` reads it back with every size and checksum verified. Layout
(documented for users in ``docs/viewer.md``)::

    package.json              manifest: sizes, layer dims, preprocessing, conventions, files
    latents_f32.bin           latent maps, float32: L = ceil(k/4) RGBA layers of H x W
    latents_f16.bin           the same as IEEE half floats
    decoder.bin               decoder weights, float32, per layer W[out][in] row-major, then b[out]
    decoder_texture_f32.bin   the same weights packed for the GLSL (RGBA32F, see export/glsl.py)
    decoder.glsl              GLSL ES 3.0 lookup + decoder functions (export/glsl.py)
    decoder.onnx              latents, light, view -> linear RGB (export/onnx.py)
    preview.png               the material decoded under one light, tone-mapped, 8-bit sRGB
    reference/ref_NN.bin      (optional) float32 H x W x 3 linear RGB images of the original
                              BTF at a few measured (light, view) pairs; ref_NN.png previews

Replacing: an existing folder is replaced only when it is a package of ours, meaning
its package.json carries ``"format": "unibtf-material-package"`` and every file in it
is listed in that manifest (`package_foreign_reason`), and only with ``replace=True``
(the CLI's ``--force``); a user's folder is never deleted (`unibtf.output_paths`).

Latent layout: array [L][H][W][4] little-endian, latent channel c in layer c // 4,
component c % 4 (zero padded when k is not a multiple of 4); row 0 is the top of the
texture (largest v), the lookup convention of `unibtf.render.texture.lookup_bilinear`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..atomic import atomic_output_dir
from ..errors import UnibtfError
from ..output_paths import check_replaceable_folder
from ..preprocess import LogStandardize
from ..sampling import directions_from_degrees
from .glsl import (WEIGHT_TEXTURE_WIDTH, decoder_layer_arrays, decoder_weight_texture,
                   generate_glsl)

__all__ = ["export_material", "export_material_from", "load_material_package", "MaterialPackage",
           "ReferenceImage", "package_foreign_reason", "check_package_target",
           "PACKAGE_FORMAT", "PACKAGE_VERSION", "DEFAULT_REFERENCE_TARGETS_DEG",
           "pack_latent_layers", "unpack_latent_layers"]

PACKAGE_FORMAT = "unibtf-material-package"
PACKAGE_VERSION = 1

DEFAULT_REFERENCE_TARGETS_DEG = (
    # (theta_light, phi_light, theta_view, phi_view): the nearest measured pair is taken
    (0.0, 0.0, 0.0, 0.0),
    (45.0, 0.0, 0.0, 0.0),
    (60.0, 180.0, 30.0, 0.0),
    (30.0, 90.0, 45.0, 270.0),
)
"""Where the reference images of the original BTF are taken by default."""

PREVIEW_LIGHT_DEG = (30.0, 45.0)
"""(theta, phi) of the preview's light; the view is the surface normal."""

LOOKUP_CONVENTION = ("u along columns (column 0 = smallest u), v along rows with row 0 "
                     "at the top (largest v); texel centres at ((j + 0.5) / W, "
                     "1 - (i + 0.5) / H); bilinear; repeat wrap "
                     "(unibtf.render.texture.lookup_bilinear)")


@dataclass
class ReferenceImage:
    """One image of the original BTF at a measured pair (distant light and view)."""

    light: np.ndarray  # (3,) unit vector, material frame
    view: np.ndarray   # (3,)
    image: np.ndarray  # (H, W, 3) float32 linear RGB, row 0 = top
    pair_index: int = -1


@dataclass
class MaterialPackage:
    """A loaded material package (see the module docstring for the files)."""

    path: Path
    manifest: dict
    latents: np.ndarray       # (H, W, k) float32 (from latents_f32.bin)
    latents_f16: np.ndarray   # (H, W, k) float16 (from latents_f16.bin)
    layers: list              # [(weight [out, in] float32, bias [out] float32), ...]
    preprocessing: LogStandardize
    references: list = field(default_factory=list)  # [ReferenceImage]

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def latent_size(self) -> int:
        return int(self.manifest["latent_size"])

    def build_decoder(self):
        """A torch `unibtf.model.decoder.Decoder` holding the package's weights."""
        import torch

        from ..model.decoder import Decoder

        hidden = self.layers[0][0].shape[0]
        dec = Decoder(self.latent_size, hidden, len(self.layers) - 1)
        with torch.no_grad():
            for lin, (w, b) in zip(dec.linear_layers(), self.layers):
                if tuple(lin.weight.shape) != w.shape:
                    raise UnibtfError(f"{self.path}: decoder layers {[w.shape for w, _ in self.layers]}"
                                      " are not a unibtf decoder (equal hidden widths)")
                lin.weight.copy_(torch.from_numpy(w))
                lin.bias.copy_(torch.from_numpy(b))
        return dec.eval()

    def decode(self, latents: np.ndarray, light: np.ndarray, view: np.ndarray) -> np.ndarray:
        """latents (N, k), light/view (N, 3) unit vectors -> (N, 3) linear RGB, float32
        (plain numpy forward pass of the package's weights)."""
        light = np.asarray(light, np.float32)
        view = np.asarray(view, np.float32)
        x = np.concatenate([np.asarray(latents, np.float32),
                            light[:, :2] / (1 + light[:, 2:3]),
                            view[:, :2] / (1 + view[:, 2:3])], axis=1)  # [N, k + 4]
        for n, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if n < len(self.layers) - 1:
                x = np.maximum(x, 0)
        return self.preprocessing.inverse(x.astype(np.float32))


# ----------------------------------------------------------------------------- layout
def pack_latent_layers(latents: np.ndarray) -> np.ndarray:
    """(H, W, k) -> [L, H, W, 4] float32 with L = ceil(k / 4), zero padded."""
    h, w, k = latents.shape
    n_layers = (k + 3) // 4
    padded = np.zeros((h, w, n_layers * 4), np.float32)
    padded[..., :k] = latents
    return np.ascontiguousarray(padded.reshape(h, w, n_layers, 4).transpose(2, 0, 1, 3))


def unpack_latent_layers(layers: np.ndarray, k: int) -> np.ndarray:
    """[L, H, W, 4] -> (H, W, k)."""
    n_layers, h, w, _ = layers.shape
    return np.ascontiguousarray(layers.transpose(1, 2, 0, 3).reshape(h, w, n_layers * 4)[..., :k])


def _tone_map_png(rgb: np.ndarray, path: Path) -> None:
    """Linear RGB (H, W, 3) -> 8-bit sRGB PNG, scaled so the 99th percentile is white."""
    from PIL import Image

    scale = float(np.percentile(rgb, 99)) or 1.0
    x = np.clip(rgb / scale, 0, 1)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    Image.fromarray((srgb * 255 + 0.5).astype(np.uint8)).save(path)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _reference_pairs(btf, targets_deg) -> list[int]:
    pairs: list[int] = []
    for tl, pl, tv, pv in targets_deg:
        i = btf.sampling.nearest_pair(directions_from_degrees(tl, pl),
                                      directions_from_degrees(tv, pv))
        if i not in pairs:
            pairs.append(i)
    return pairs


# ----------------------------------------------------------------------------- write
def package_foreign_reason(path: str | os.PathLike) -> str | None:
    """None when the folder ``path`` is a material package written by `export_material`
    (our manifest, and nothing in the folder that the manifest does not list); else why
    it is not one, to name in an error."""
    path = Path(path)
    mpath = path / "package.json"
    if not mpath.is_file() or mpath.is_symlink():
        return "no package.json"
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return "package.json is not valid JSON"
    if not isinstance(manifest, dict) or manifest.get("format") != PACKAGE_FORMAT:
        return f"package.json is not a {PACKAGE_FORMAT} manifest"
    if not isinstance(manifest.get("files"), dict):
        return "package.json lists no files"
    listed = set(manifest["files"]) | {"package.json"}
    foreign_dir = None
    for p in sorted(path.rglob("*")):
        rel = p.relative_to(path).as_posix()
        if p.is_symlink() or (not p.is_dir() and rel not in listed):
            return f"{rel} is not one of its files"
        if p.is_dir() and foreign_dir is None and not any(f.startswith(rel + "/") for f in listed):
            foreign_dir = f"{rel}/ is not one of its folders"
    return foreign_dir


def check_package_target(out_dir: str | os.PathLike, replace: bool = False) -> None:
    """Raise `UnibtfError` unless ``out_dir`` is missing, an empty folder, or (with
    ``replace``) a package of ours: nothing else is ever replaced."""
    check_replaceable_folder(out_dir, package_foreign_reason, replace, "material package",
                             "pass --force (replace=True)")


def export_material(codec, latents, out_dir, reference_btf=None, name: str | None = None,
                    reference_pairs=None, onnx: bool = True, progress: bool = False,
                    replace: bool = False) -> Path:
    """Write a material package for ``latents`` (H, W, k) decoded by ``codec``.

    ``reference_btf``: the original BTF (same H x W) whose images at ``reference_pairs``
    (pair indices; default: nearest to `DEFAULT_REFERENCE_TARGETS_DEG`) are stored for
    the viewer's A/B split. ``onnx=False`` skips decoder.onnx. ``replace``: replace an
    existing package of ours (never any other folder, `check_package_target`).
    Returns the folder.
    """
    from ..encode import decode_latents

    check_package_target(out_dir, replace)

    latents = np.asarray(latents, dtype=np.float32)
    k = codec.latent_size
    if latents.ndim != 3 or latents.shape[2] != k:
        raise UnibtfError(f"latent maps must be (H, W, {k}) for this codec, got {latents.shape}")
    if not np.isfinite(latents).all():
        raise UnibtfError("latent maps contain NaN or Inf")
    h, w, _ = latents.shape
    out_dir = Path(out_dir)
    name = name or (getattr(reference_btf, "name", "") or out_dir.name)
    layers = decoder_layer_arrays(codec)
    pre = codec.preprocessing

    with atomic_output_dir(out_dir) as tmp:
        packed = pack_latent_layers(latents)  # [L, H, W, 4]
        (tmp / "latents_f32.bin").write_bytes(packed.astype("<f4").tobytes())
        (tmp / "latents_f16.bin").write_bytes(packed.astype("<f2").tobytes())

        layer_records, blob, offset = [], [], 0
        for n, (wt, b) in enumerate(layers):
            layer_records.append({"in": int(wt.shape[1]), "out": int(wt.shape[0]),
                                  "activation": "relu" if n < len(layers) - 1 else "none",
                                  "weight_offset": offset, "bias_offset": offset + wt.size})
            blob += [wt.astype("<f4").ravel(), b.astype("<f4")]
            offset += wt.size + b.size
        (tmp / "decoder.bin").write_bytes(np.concatenate(blob).tobytes())

        tex, tex_layers = decoder_weight_texture(layers, k, WEIGHT_TEXTURE_WIDTH)
        (tmp / "decoder_texture_f32.bin").write_bytes(tex.astype("<f4").tobytes())
        (tmp / "decoder.glsl").write_text(generate_glsl(codec, WEIGHT_TEXTURE_WIDTH))
        if onnx:
            from .onnx import export_onnx

            export_onnx(codec, tmp / "decoder.onnx")

        pl = directions_from_degrees(*PREVIEW_LIGHT_DEG)
        preview = decode_latents(codec, latents, pl, np.array([0.0, 0.0, 1.0]))  # (H, W, 3)
        _tone_map_png(preview, tmp / "preview.png")
        # an exposure that maps the preview's 99th percentile to 0.8 (the viewer's start)
        p99 = float(np.percentile(preview, 99))
        exposure_ev = float(np.clip(np.log2(0.8 / p99), -12, 12)) if p99 > 0 else 0.0

        references = []
        if reference_btf is not None:
            if (reference_btf.height, reference_btf.width) != (h, w):
                raise UnibtfError(f"reference BTF is {reference_btf.height} x {reference_btf.width}"
                                  f" texels but the latent maps are {h} x {w}")
            pairs = (list(reference_pairs) if reference_pairs is not None
                     else _reference_pairs(reference_btf, DEFAULT_REFERENCE_TARGETS_DEG))
            (tmp / "reference").mkdir()
            for j, i in enumerate(pairs):
                img = np.asarray(reference_btf.image(int(i)), np.float32)  # (H, W, 3)
                stem = f"reference/ref_{j:02d}"
                (tmp / f"{stem}.bin").write_bytes(img.astype("<f4").tobytes())
                _tone_map_png(img, tmp / f"{stem}.png")
                references.append({
                    "file": f"{stem}.bin", "png": f"{stem}.png", "pair_index": int(i),
                    "light": [float(c) for c in reference_btf.sampling.light[i]],
                    "view": [float(c) for c in reference_btf.sampling.view[i]],
                    "height": h, "width": w, "dtype": "float32", "channels": 3})

        files = {}
        for p in sorted(tmp.rglob("*")):
            if p.is_file():
                rel = p.relative_to(tmp).as_posix()
                files[rel] = {"bytes": p.stat().st_size, "sha256": _sha256(p)}
        manifest = {
            "format": PACKAGE_FORMAT,
            "version": PACKAGE_VERSION,
            "name": name,
            "latent_size": k,
            "height": h,
            "width": w,
            "latent_layers": int(packed.shape[0]),
            "latent_layout": "[layer][row][col][rgba] little-endian; channel c -> layer c//4, "
                             "component c%4; zero padded; row 0 = top (largest v)",
            "lookup": LOOKUP_CONVENTION,
            "stereographic": "s(d) = (d.x, d.y) / (1 + d.z), d a unit vector in the material "
                             "frame (z = normal, x = texture u)",
            "decoder_input": "concat(latent[0:k], s(light), s(view))",
            "layers": layer_records,
            "decoder_texture": {"file": "decoder_texture_f32.bin", "width": int(tex.shape[1]),
                                "height": int(tex.shape[0]), "format": "RGBA32F",
                                "layers": tex_layers},
            "preprocessing": {"eps": pre.eps, "mu": pre.mu, "sigma": pre.sigma,
                              "to_linear_rgb": "exp(y * sigma + mu) - eps"},
            "preview": {"file": "preview.png", "light_deg": list(PREVIEW_LIGHT_DEG),
                        "view_deg": [0.0, 0.0]},
            "display": {"exposure_ev": round(exposure_ev, 2)},
            "references": references,
            "codec": {"source": str(getattr(codec, "source_path", "")) or None,
                      "config": codec.config.to_dict()},
            "files": files,
        }
        (tmp / "package.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return out_dir


# ----------------------------------------------------------------------------- read
def _read_manifest(path: Path) -> dict:
    mpath = path / "package.json"
    if not mpath.is_file():
        raise UnibtfError(f"{path}: not a material package (no package.json)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UnibtfError(f"{mpath}: not valid JSON ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != PACKAGE_FORMAT:
        raise UnibtfError(f"{mpath}: not a {PACKAGE_FORMAT} manifest")
    if manifest.get("version") != PACKAGE_VERSION:
        raise UnibtfError(f"{mpath}: package version {manifest.get('version')} is not "
                          f"supported (this unibtf reads version {PACKAGE_VERSION})")
    for key in ("name", "latent_size", "height", "width", "latent_layers", "layers",
                "preprocessing", "files"):
        if key not in manifest:
            raise UnibtfError(f"{mpath}: missing key {key!r}")
    return manifest


def _read_floats(path: Path, rel: str, manifest: dict, count: int, dtype: str) -> np.ndarray:
    if not isinstance(rel, str) or not rel or Path(rel).is_absolute() \
            or ".." in Path(rel).parts or "\\" in rel:
        raise UnibtfError(f"{path / 'package.json'}: file name {rel!r} is not a relative path "
                          "inside the package")
    p = path / rel
    if not p.is_file():
        raise UnibtfError(f"{p}: file listed in the package is missing")
    expect = count * np.dtype(dtype).itemsize
    if p.stat().st_size != expect:  # before reading: a damaged manifest allocates nothing
        raise UnibtfError(f"{p}: {p.stat().st_size} bytes, expected {expect} (truncated or "
                          "corrupted)")
    data = p.read_bytes()
    if len(data) != expect:
        raise UnibtfError(f"{p}: {len(data)} bytes, expected {expect} (truncated or corrupted)")
    entry = manifest["files"].get(rel, {})
    want = entry.get("sha256") if isinstance(entry, dict) else None
    if want and hashlib.sha256(data).hexdigest() != want:
        raise UnibtfError(f"{p}: checksum mismatch (corrupted)")
    return np.frombuffer(data, dtype=dtype)


def _count(value, what: str, mpath: Path, low: int = 1) -> int:
    """A manifest's integer field, at least ``low``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise UnibtfError(f"{mpath}: {what} must be an integer >= {low}, got {value!r:.40}")
    return value


def _finite(v) -> bool:
    """Whether a JSON value is a finite number (not a bool, not an int past float range)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _check_manifest_fields(m: dict, mpath: Path) -> None:
    """Types and ranges of the fields `load_material_package` reads (a damaged manifest
    is an error naming it, never a TypeError or an allocation of what it claims)."""
    for key in ("height", "width", "latent_size", "latent_layers"):
        _count(m[key], key, mpath)
    if not isinstance(m["files"], dict) or not isinstance(m["preprocessing"], dict):
        raise UnibtfError(f"{mpath}: 'files' and 'preprocessing' must be objects")
    if not isinstance(m["layers"], list) or not m["layers"]:
        raise UnibtfError(f"{mpath}: 'layers' must be a non-empty list")
    for i, layer in enumerate(m["layers"]):
        if not isinstance(layer, dict):
            raise UnibtfError(f"{mpath}: layers[{i}] must be an object")
        for key, low in (("in", 1), ("out", 1), ("weight_offset", 0), ("bias_offset", 0)):
            _count(layer.get(key), f"layers[{i}].{key}", mpath, low)
    refs = m.get("references", [])
    if not isinstance(refs, list) or not all(isinstance(r, dict) for r in refs):
        raise UnibtfError(f"{mpath}: 'references' must be a list of objects")
    for i, r in enumerate(refs):
        for key in ("light", "view"):
            v = r.get(key)
            if not isinstance(v, list) or len(v) != 3 or not all(_finite(c) for c in v):
                raise UnibtfError(f"{mpath}: references[{i}].{key} must be 3 finite numbers")
        if not isinstance(r.get("pair_index", -1), int):
            raise UnibtfError(f"{mpath}: references[{i}].pair_index must be an integer")
    p = m["preprocessing"]
    for key in ("eps", "mu", "sigma"):
        v = p.get(key)
        if not _finite(v):
            raise UnibtfError(f"{mpath}: preprocessing.{key} must be a finite number, got "
                              f"{v!r:.40}")


def load_material_package(path: str | os.PathLike) -> MaterialPackage:
    """Read a package folder written by `export_material`; sizes and checksums checked."""
    path = Path(path)
    m = _read_manifest(path)
    _check_manifest_fields(m, path / "package.json")
    h, w, k, n_layers = (int(m[key]) for key in ("height", "width", "latent_size", "latent_layers"))
    if n_layers != (k + 3) // 4:
        raise UnibtfError(f"{path / 'package.json'}: {n_layers} latent layers for k = {k}")
    count = n_layers * h * w * 4
    f32 = _read_floats(path, "latents_f32.bin", m, count, "<f4").reshape(n_layers, h, w, 4)
    f16 = _read_floats(path, "latents_f16.bin", m, count, "<f2").reshape(n_layers, h, w, 4)
    n_weights = sum(l["in"] * l["out"] + l["out"] for l in m["layers"])
    blob = _read_floats(path, "decoder.bin", m, n_weights, "<f4")
    layers = []
    for i, l in enumerate(m["layers"]):
        wo, bo = int(l["weight_offset"]), int(l["bias_offset"])
        if wo + l["in"] * l["out"] > len(blob) or bo + l["out"] > len(blob) \
                or (i and l["in"] != m["layers"][i - 1]["out"]):
            raise UnibtfError(f"{path / 'package.json'}: layers[{i}] does not fit decoder.bin "
                              f"({len(blob)} floats) or its previous layer")
        layers.append((blob[wo:wo + l["in"] * l["out"]].reshape(l["out"], l["in"]).copy(),
                       blob[bo:bo + l["out"]].copy()))
    if layers[0][0].shape[1] != k + 4 or layers[-1][0].shape[0] != 3:
        raise UnibtfError(f"{path / 'package.json'}: decoder layers do not take k + 4 = {k + 4} "
                          "inputs to 3 outputs")
    p = m["preprocessing"]
    try:
        pre = LogStandardize(eps=float(p["eps"]), mu=float(p["mu"]), sigma=float(p["sigma"]))
    except UnibtfError as e:
        raise UnibtfError(f"{path / 'package.json'}: preprocessing: {e}") from None
    refs = []
    for r in m.get("references", []):
        img = _read_floats(path, r.get("file"), m, h * w * 3, "<f4").reshape(h, w, 3)
        refs.append(ReferenceImage(np.array(r["light"]), np.array(r["view"]), img.copy(),
                                   int(r.get("pair_index", -1))))
    from ..latent_io import check_latent_values

    lat32 = check_latent_values(unpack_latent_layers(f32, k), path / "latents_f32.bin")
    lat16 = check_latent_values(unpack_latent_layers(f16, k), path / "latents_f16.bin")
    return MaterialPackage(path, m, lat32, lat16, layers, pre, refs)


# ----------------------------------------------------------------------------- inputs
def export_material_from(material, out_dir, model=None, latent_size: int | None = None,
                         name: str | None = None, onnx: bool = True,
                         progress: bool = True, replace: bool = False) -> Path:
    """`export_material` for what the CLI accepts: a latent-map file (.npy / .exr /
    .safetensors, `unibtf.latent_io`) or a BTF (anything `unibtf.open` reads; encoded with
    the model, and its images at a few measured pairs kept as references).

    ``model``: a saved codec path, or None / ``"default"`` for the shipped codec
    (`load_codec`) with ``latent_size`` (default: the latent file's k, else 32).
    ``replace``: as in `export_material`; checked, like the inputs, before any work.
    """
    from ..latent_io import LATENT_SUFFIXES, read_latents
    from ..model.codec import load_codec
    from ..output_paths import check_outputs

    material = Path(material)
    check_outputs([out_dir], [material, model])
    check_package_target(out_dir, replace)

    if material.suffix.lower() in LATENT_SUFFIXES and material.is_file():
        latents, meta = read_latents(material)
        codec = load_codec(model, latent_size or latents.shape[2])
        if latents.shape[2] != codec.latent_size:
            raise UnibtfError(f"{material}: latent size {latents.shape[2]} does not match the "
                              f"model's {codec.latent_size}")
        return export_material(codec, latents, out_dir, None,
                               name or meta.get("name") or material.stem, onnx=onnx,
                               replace=replace)
    from ..encode import encode_btf
    from ..formats import open as open_btf

    btf = open_btf(material)
    codec = load_codec(model, latent_size or 32)
    latents = encode_btf(codec, btf, progress=progress)
    return export_material(codec, latents, out_dir, btf, name or btf.name or material.stem,
                           onnx=onnx, replace=replace)
