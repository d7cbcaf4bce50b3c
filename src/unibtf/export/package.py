"""The material package: one folder that a real-time engine or the web viewer loads.

`export_material` writes it (atomically: the folder appears whole or not at all) and
`load_material_package` reads it back with every size and checksum verified (the reader
lives in `unibtf.package_io`, a layer below both this exporter and the Mitsuba plugin;
its names are re-exported here). Layout
(documented for users in ``docs/viewer.md``)::

    package.json              manifest: sizes, layer dims, preprocessing, conventions
                              (direction_encoding: how the decoder's direction inputs are
                              computed from s(light), s(view)), files
    latents_FMT.bin           latent maps: L = ceil(k/4) RGBA layers of H x W in one storage
                              format (latents_f32 / _f16 / _u8 / _u4 / _bc7.bin,
                              `unibtf.export.latent_formats`; package.json's latent_format
                              records it with per-layer ranges, byte counts and checksums)
    decoder.bin               decoder weights, float32, per layer W[out][in] row-major, then b[out]
                              (a basis decoder's: the basis MLP's layers, then the
                              coefficient MLP's; package.json's decoder_kind, basis_size
                              and each layer's part say so)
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
Packages written before latent formats existed hold latents_f32.bin and latents_f16.bin
and no latent_format record; the reader takes them as float32.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_output_dir
from ..errors import UnibtfError
from ..output_paths import check_replaceable_folder
from ..package_io import (
    PACKAGE_FORMAT,
    PACKAGE_VERSION,
    MaterialPackage,
    ReferenceImage,
    load_material_package,
    pack_latent_layers,
    unpack_latent_layers,
)
from ..sampling import directions_from_degrees
from .glsl import (
    WEIGHT_TEXTURE_WIDTH,
    decoder_layer_arrays,
    decoder_layout,
    decoder_weight_texture,
    direction_encoding_of,
    generate_glsl,
)
from .latent_formats import DEFAULT_LATENT_FORMAT, decode_latents, encode_latents
from .latent_formats import latent_format as get_latent_format

__all__ = ["export_material", "export_material_from", "load_material_package", "MaterialPackage",
           "ReferenceImage", "package_foreign_reason", "check_package_target",
           "PACKAGE_FORMAT", "PACKAGE_VERSION", "DEFAULT_REFERENCE_TARGETS_DEG",
           "pack_latent_layers", "unpack_latent_layers", "describe_package"]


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
    check_replaceable_folder(out_dir, package_foreign_reason, replace, "material package")


def export_material(codec, latents, out_dir, reference_btf=None, name: str | None = None,
                    reference_pairs=None, onnx: bool = True, progress: bool = False,
                    replace: bool = False, latent_format: str = DEFAULT_LATENT_FORMAT) -> Path:
    """Write a material package for ``latents`` (H, W, k) decoded by ``codec``.

    ``reference_btf``: the original BTF (same H x W) whose images at ``reference_pairs``
    (pair indices; default: nearest to `DEFAULT_REFERENCE_TARGETS_DEG`) are stored for
    the viewer's A/B split. ``onnx=False`` skips decoder.onnx. ``replace``: replace an
    existing package of ours (never any other folder, `check_package_target`).
    ``latent_format``: how the latents are stored (`unibtf.export.latent_formats`: float32,
    float16, uint8, uint4, bc7); the preview is decoded from the stored (quantised)
    latents. Returns the folder.
    """
    from ..encode import decode_latents as decode_maps

    check_package_target(out_dir, replace)
    fmt = get_latent_format(latent_format)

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
    basis = decoder_layout(codec)
    encoding = direction_encoding_of(codec)  # (direction_encoding, L)
    pre = codec.preprocessing

    with atomic_output_dir(out_dir) as tmp:
        data, latent_record = encode_latents(latents, fmt.name)
        (tmp / fmt.file).write_bytes(data)
        latents = decode_latents(data, latent_record, fmt.file)  # what a reader gets

        layer_records, blob, offset = [], [], 0
        for n, (wt, b) in enumerate(layers):
            last = n == len(layers) - 1 or (basis is not None and n == basis[1] - 1)
            layer_records.append({"in": int(wt.shape[1]), "out": int(wt.shape[0]),
                                  "activation": "none" if last else "relu",
                                  "weight_offset": offset, "bias_offset": offset + wt.size})
            if basis is not None:
                layer_records[-1]["part"] = "basis" if n < basis[1] else "coefficients"
            blob += [wt.astype("<f4").ravel(), b.astype("<f4")]
            offset += wt.size + b.size
        (tmp / "decoder.bin").write_bytes(np.concatenate(blob).tobytes())

        tex, tex_layers = decoder_weight_texture(layers, k, WEIGHT_TEXTURE_WIDTH, basis)
        (tmp / "decoder_texture_f32.bin").write_bytes(tex.astype("<f4").tobytes())
        (tmp / "decoder.glsl").write_text(generate_glsl(codec, WEIGHT_TEXTURE_WIDTH))
        if onnx:
            from .onnx import export_onnx

            export_onnx(codec, tmp / "decoder.onnx")

        pl = directions_from_degrees(*PREVIEW_LIGHT_DEG)
        preview = decode_maps(codec, latents, pl, np.array([0.0, 0.0, 1.0]))  # (H, W, 3)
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
            "latent_layers": (k + 3) // 4,
            "latent_format": latent_record,
            "latent_layout": "[layer][row][col][rgba] little-endian; channel c -> layer c//4, "
                             "component c%4; zero padded; row 0 = top (largest v)",
            "lookup": LOOKUP_CONVENTION,
            "stereographic": "s(d) = (d.x, d.y) / (1 + d.z), d a unit vector in the material "
                             "frame (z = normal, x = texture u)",
            "decoder_input": "concat(latent[0:k], s(light), s(view))",
            **_direction_manifest(*encoding),
            **({} if basis is None else _basis_manifest(basis, *encoding)),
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
            "source_btf": None if reference_btf is None else {
                "pairs": len(reference_btf.sampling),
                "sampling": getattr(reference_btf.sampling, "name", None),
                "raw_float16_bytes": h * w * len(reference_btf.sampling) * 3 * 2},
            "codec": {"source": str(getattr(codec, "source_path", "")) or None,
                      "config": codec.config.to_dict()},
            "files": files,
        }
        (tmp / "package.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return out_dir


DIRECTION_FEATURES_WORDS = (
    "x = (s(light), s(view)), and for 'half' then (s(h), s(d)): h = (l + v) / |l + v|, d = "
    "the light l in the frame where h is the pole: r = sqrt(h.x^2 + h.y^2), (c, s) = "
    "(h.x, h.y) / r, or (1, 0) where r <= 1e-9, p = (c l.x + s l.y, c l.y - s l.x, l.z), "
    "d = (h.z p.x - r p.z, p.y, r p.x + h.z p.z), s(d) dividing by max(1 + d.z, 1e-6) (l, v "
    "the unit vectors of s(light), s(view)); the inputs are [x, sin(pi x), cos(pi x), "
    "sin(2 pi x), cos(2 pi x), ..., cos(2^(L-1) pi x)], L = direction_frequencies "
    "(docs/method.md \"Direction features\")")
"""The manifest's ``direction_features`` for the ``fourier`` and ``half`` encodings."""


def _direction_manifest(encoding: str, frequencies: int) -> dict:
    """The manifest keys of the decoder's direction encoding
    (`unibtf.model.decoder.direction_features`): ``direction_encoding`` in every package
    (absent in packages written before it: ``"stereographic"``); the other encodings add
    L and the formula."""
    if encoding == "stereographic":
        return {"direction_encoding": encoding}
    return {"direction_encoding": encoding, "direction_frequencies": int(frequencies),
            "direction_features": DIRECTION_FEATURES_WORDS}


def _basis_manifest(basis: tuple[int, int], encoding: str = "stereographic",
                    frequencies: int = 0) -> dict:
    """The manifest keys of a basis decoder (`unibtf.model.basis_decoder`); a package of
    the concatenating MLP has none of them."""
    from ..model.decoder import direction_feature_count

    m, _ = basis
    inputs = "s(light), s(view)" if encoding == "stereographic" else (
        f"the {direction_feature_count(encoding, frequencies)} direction features of "
        f"s(light), s(view) (direction_encoding {encoding!r}, L = {frequencies}: "
        "direction_features)")
    return {
        "decoder_kind": "basis",
        "basis_size": m,
        "decoder_input": f"basis MLP (the layers of part 'basis'): {inputs}; "
                         "coefficient MLP (part 'coefficients', absent when c = latent): "
                         "latent[0:k]",
        "decoder_output": f"h = basis MLP output viewed as [M + 1][3] (M = {m}), c = "
                          "coefficients (the latent itself without a coefficient MLP); "
                          "preprocessed RGB y = h[0] + (1 / sqrt(M)) sum_j c[j] h[j + 1]",
    }


# ----------------------------------------------------------------------------- inputs
def export_material_from(material, out_dir, model=None, latent_size: int | None = None,
                         name: str | None = None, onnx: bool = True,
                         progress: bool = True, replace: bool = False,
                         latent_format: str = DEFAULT_LATENT_FORMAT) -> Path:
    """`export_material` for what the CLI accepts: a latent-map file (.npy / .exr /
    .safetensors, `unibtf.latent_io`) or a BTF (anything `unibtf.open` reads; encoded with
    the model, and its images at a few measured pairs kept as references).

    ``model``: a saved codec path, or None / ``"default"`` for the model a latent file's
    metadata names (an adapted codec beside it, `unibtf.encode.codec_for_latents`), else
    the shipped codec (`load_codec`) of ``latent_size`` (default: the latent file's k, else 32).
    ``replace``, ``latent_format``: as in `export_material`; checked, like the inputs,
    before any work.
    """
    from ..encode import codec_for_latents
    from ..latent_io import LATENT_SUFFIXES, read_latents
    from ..model.codec import load_codec
    from ..output_paths import check_outputs

    material = Path(material)
    check_outputs([out_dir], [material, model])
    check_package_target(out_dir, replace)
    get_latent_format(latent_format)

    if material.suffix.lower() in LATENT_SUFFIXES and material.is_file():
        latents, meta = read_latents(material)
        codec = codec_for_latents(material, meta, model, latent_size or latents.shape[2])
        if latents.shape[2] != codec.latent_size:
            raise UnibtfError(f"{material}: latent size {latents.shape[2]} does not match the "
                              f"model's {codec.latent_size}")
        return export_material(codec, latents, out_dir, None,
                               name or meta.get("name") or material.stem, onnx=onnx,
                               replace=replace, latent_format=latent_format)
    from ..encode import encode_btf
    from ..formats import open as open_btf

    btf = open_btf(material)
    codec = load_codec(model, latent_size or 32)
    latents = encode_btf(codec, btf, progress=progress)
    return export_material(codec, latents, out_dir, btf, name or btf.name or material.stem,
                           onnx=onnx, replace=replace, latent_format=latent_format)


# ----------------------------------------------------------------------------- describe
def describe_package(path: str | os.PathLike) -> dict:
    """What ``unibtf info PKG`` prints: the package loaded (every size and checksum
    checked), its latent format, bytes per texel, byte counts and the compression ratio
    against the raw float16 BTF of the same texels and pairs (when the package was
    exported from a BTF, which records its pair count)."""
    pkg = load_material_package(path)
    m = pkg.manifest
    h, w, k = int(m["height"]), int(m["width"]), pkg.latent_size
    files = m["files"]
    fmt = get_latent_format(pkg.latent_format)
    latent_files = [fmt.file] if "latent_format" in m else \
        [f for f in ("latents_f32.bin", "latents_f16.bin") if f in files]
    latent_bytes = sum(int(files[f]["bytes"]) for f in latent_files)
    decoder_bytes = int(files["decoder.bin"]["bytes"])
    total = sum(int(r["bytes"]) for r in files.values())
    info = {"package": str(pkg.path), "name": pkg.name, "texels": f"{h} x {w}",
            "latent_size": k, "latent_format": f"{fmt.name} ({fmt.description})",
            "latent_bytes_per_texel": latent_bytes / (h * w),
            "latent_bits_per_texel": 8 * latent_bytes / (h * w),
            "latent_bytes": latent_bytes, "decoder_bytes": decoder_bytes,
            "total_bytes": total, "files": len(files)}
    src = m.get("source_btf")
    if isinstance(src, dict) and isinstance(src.get("raw_float16_bytes"), int):
        raw = src["raw_float16_bytes"]
        info["raw_float16_btf_bytes"] = f"{raw} ({h} x {w} texels x {src.get('pairs')} pairs x 3)"
        info["compression_ratio"] = (f"{raw / (latent_bytes + decoder_bytes):.1f} : 1 (raw float16 "
                                     f"BTF / latents + decoder.bin); {raw / latent_bytes:.1f} : 1 "
                                     "latents alone")
    else:
        info["compression_ratio"] = ("unknown: the package was exported from latent maps and "
                                     "records no BTF (export a BTF to have it)")
    return info
