"""Reading a material package (the folder `unibtf.export.package` writes): its manifest,
files, sizes and checksums, and the loaded `MaterialPackage`.

A lower layer than both of its users: `unibtf.export.package` writes packages and
re-exports these names; `unibtf.render.mitsuba_bsdf` loads them for its ``material``
property without importing the exporter. The file layout and the latent layer layout
are documented in `unibtf.export.package` (and for users in ``docs/viewer.md``).

Two decoder kinds: the concatenating MLP (no ``decoder_kind`` key, or ``"mlp"``) and the
basis decoder (``"decoder_kind": "basis"``, ``basis_size`` M, each layer's ``part``
``"basis"`` (first: the F direction features -> 3 (M + 1)) or ``"coefficients"``
(latent -> M; none when c = latent); `unibtf.model.basis_decoder`). A basis decoder whose
output layer reads its last N hidden layers (a material-adapted codec's
``decoder_reads_layers``) has wider later hidden layers (`hidden_widths`): the reader takes
N from the manifest's codec config, or, in a package without one, from the widths.

The direction encoding (``direction_encoding``, absent in packages written before it:
``"stereographic"``; ``direction_frequencies`` L for ``"fourier"`` and ``"half"``): how
the decoder's direction inputs follow from s(light), s(view)
(`unibtf.model.decoder.direction_features`, docs/method.md "Direction features"). The
basis decoder takes every encoding, the concatenating MLP only the stereographic one;
the reader checks the first layer's width against it and decodes with it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UnibtfError
from .latent_io import check_latent_values
from .preprocess import LogStandardize

__all__ = ["load_material_package", "MaterialPackage", "ReferenceImage", "PACKAGE_FORMAT",
           "PACKAGE_VERSION", "pack_latent_layers", "unpack_latent_layers"]

PACKAGE_FORMAT = "unibtf-material-package"
PACKAGE_VERSION = 1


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
    latents: np.ndarray       # (H, W, k) float32, decoded from the package's latent format
    layers: list              # [(weight [out, in] float32, bias [out] float32), ...]
    preprocessing: LogStandardize
    references: list = field(default_factory=list)  # [ReferenceImage]

    @property
    def latents_f16(self) -> np.ndarray:
        """The latents rounded to half floats, (H, W, k) float16."""
        return self.latents.astype(np.float16)

    @property
    def latent_format(self) -> str:
        """The storage format of the latents (`unibtf.export.latent_formats`); packages
        written before formats existed hold float32 (and a float16 copy)."""
        record = self.manifest.get("latent_format")
        return record["name"] if isinstance(record, dict) else "float32"

    @property
    def name(self) -> str:
        """The material's name (from the manifest)."""
        return self.manifest["name"]

    @property
    def latent_size(self) -> int:
        """k, the latent size (from the manifest)."""
        return int(self.manifest["latent_size"])

    @property
    def decoder_kind(self) -> str:
        """``"mlp"`` (the concatenating decoder) or ``"basis"`` (from the manifest)."""
        return str(self.manifest.get("decoder_kind", "mlp"))

    @property
    def basis_layers(self) -> int:
        """How many of `layers` are the basis MLP's (0 for the concatenating decoder)."""
        if self.decoder_kind != "basis":
            return 0
        return sum(1 for r in self.manifest["layers"] if r.get("part") == "basis")

    @property
    def decoder_reads_layers(self) -> int:
        """N: the hidden layers the basis decoder's output layer reads (its hidden widths,
        `unibtf.model.basis_decoder.hidden_widths`): the manifest's codec config's, where it
        records one (1 in a config written before the field), else inferred from the layer
        widths where they fit exactly one N (else 1, and `build_decoder` names the widths);
        1 for the concatenating decoder."""
        if self.decoder_kind != "basis":
            return 1
        record = self.manifest.get("codec")
        config = record.get("config") if isinstance(record, dict) else None
        if isinstance(config, dict):
            return _count(config.get("decoder_reads_layers", 1),
                          "codec.config.decoder_reads_layers", self.path / "package.json")
        from .model.basis_decoder import hidden_widths

        widths = [int(w.shape[0]) for w, _ in self.layers[:self.basis_layers - 1]]
        fits = [n for n in range(1, len(widths) + 1)
                if hidden_widths(widths[0], len(widths), n, self.basis_size) == widths]
        return fits[0] if len(fits) == 1 else 1

    @property
    def basis_size(self) -> int:
        """M, the basis decoder's number of basis functions (0 for the concatenating one)."""
        return int(self.manifest["basis_size"]) if self.decoder_kind == "basis" else 0

    @property
    def direction_encoding(self) -> str:
        """How the decoder's direction inputs are computed (from the manifest; packages
        written before the key: ``"stereographic"``)."""
        return str(self.manifest.get("direction_encoding", "stereographic"))

    @property
    def direction_frequencies(self) -> int:
        """L of the ``fourier`` / ``half`` encodings (from the manifest; the stereographic
        one has none and gives `CodecConfig`'s default, 4, which it does not use)."""
        return int(self.manifest.get("direction_frequencies", 4))

    def direction_features(self, light_s: np.ndarray, view_s: np.ndarray) -> np.ndarray:
        """[N, 2] stereographic light and view -> [N, F] float32: the decoder's direction
        inputs under the package's encoding (`unibtf.model.decoder.direction_features`)."""
        import torch

        from .model.decoder import direction_features

        with torch.no_grad():
            return direction_features(
                torch.from_numpy(np.ascontiguousarray(light_s, np.float32)),
                torch.from_numpy(np.ascontiguousarray(view_s, np.float32)),
                self.direction_encoding, self.direction_frequencies).numpy()

    def build_decoder(self):
        """A torch decoder holding the package's weights: `unibtf.model.decoder.Decoder`
        or `unibtf.model.basis_decoder.BasisDecoder`."""
        import torch

        from .model.basis_decoder import BasisDecoder
        from .model.decoder import Decoder

        hidden = self.layers[0][0].shape[0]
        n_net = self.basis_layers
        reads = self.decoder_reads_layers
        if self.decoder_kind == "basis":
            own = n_net < len(self.layers)  # a coefficient MLP of its own
            try:
                dec = BasisDecoder(self.latent_size, hidden, n_net - 1,
                                   direction_encoding=self.direction_encoding,
                                   direction_frequencies=self.direction_frequencies,
                                   basis_size=self.basis_size if own else 0, reads_layers=reads)
            except UnibtfError as e:  # the config's decoder_reads_layers past the layers
                raise UnibtfError(f"{self.path / 'package.json'}: {e}") from None
        else:
            dec = Decoder(self.latent_size, hidden, len(self.layers) - 1)
        widths = "equal hidden widths" if reads == 1 else (
            f"the hidden widths of an output layer reading {reads} hidden layers, "
            "unibtf.model.basis_decoder.hidden_widths")
        with torch.no_grad():
            for lin, (w, b) in zip(dec.linear_layers(), self.layers):
                if tuple(lin.weight.shape) != w.shape:
                    raise UnibtfError(
                        f"{self.path}: decoder layers {[w.shape for w, _ in self.layers]}"
                        f" are not a unibtf decoder ({widths})"
                    )
                lin.weight.copy_(torch.from_numpy(w))
                lin.bias.copy_(torch.from_numpy(b))
        return dec.eval()

    def build_codec(self):
        """A `unibtf.UniversalCodec` that decodes like the package: its architecture from
        the manifest's codec config, the package's decoder weights and preprocessing. Its
        encoder is freshly initialised (a package ships no encoder): use it to decode only."""
        from .model.codec import CodecConfig, UniversalCodec

        mpath = self.path / "package.json"
        record = self.manifest.get("codec")
        config = record.get("config") if isinstance(record, dict) else None
        cfg = (CodecConfig.from_dict(config, f"{mpath} codec.config") if config is not None
               else CodecConfig(latent_size=self.latent_size,
                                decoder_hidden=int(self.layers[0][0].shape[0]),
                                decoder_layers=(self.basis_layers or len(self.layers)) - 1,
                                decoder_reads_layers=self.decoder_reads_layers,
                                decoder_kind=self.decoder_kind,
                                direction_encoding=self.direction_encoding,
                                direction_frequencies=self.direction_frequencies,
                                basis_size=self.basis_size
                                if len(self.layers) > self.basis_layers > 0 else 0))
        enc, freq = self.direction_encoding, self.direction_frequencies
        if cfg.latent_size != self.latent_size or cfg.direction_encoding != enc \
                or (enc != "stereographic" and cfg.direction_frequencies != freq) \
                or cfg.decoder_kind != self.decoder_kind:
            cfg_enc = cfg.direction_encoding if cfg.direction_encoding == "stereographic" \
                else f"{cfg.direction_encoding}, L = {cfg.direction_frequencies}"
            pkg_enc = enc if enc == "stereographic" else f"{enc} (L = {freq})"
            raise UnibtfError(f"{mpath}: codec.config (k = {cfg.latent_size}, {cfg_enc}, "
                              f"{cfg.decoder_kind}) does not describe the package's {pkg_enc} "
                              f"{self.decoder_kind} decoder of k = {self.latent_size}")
        codec = UniversalCodec(cfg).eval()
        src = self.build_decoder().state_dict()
        dst = codec.decoder.state_dict()
        if [v.shape for v in src.values()] != [v.shape for v in dst.values()]:
            raise UnibtfError(f"{mpath}: the decoder layers do not match codec.config")
        codec.decoder.load_state_dict(dict(zip(dst.keys(), src.values())))
        codec.preprocessing = self.preprocessing
        return codec

    def decode(self, latents: np.ndarray, light: np.ndarray, view: np.ndarray) -> np.ndarray:
        """latents (N, k), light/view (N, 3) unit vectors -> (N, 3) linear RGB, float32
        (plain numpy forward pass of the package's weights)."""
        light = np.asarray(light, np.float32)
        view = np.asarray(view, np.float32)
        dirs = [light[:, :2] / (1 + light[:, 2:3]), view[:, :2] / (1 + view[:, 2:3])]
        lat = np.asarray(latents, np.float32)
        n_net = self.basis_layers
        if not n_net:
            x = _mlp(self.layers, np.concatenate([lat, *dirs], axis=1))  # [N, k + 4] -> [N, 3]
        else:
            m = self.basis_size
            feats = np.concatenate(dirs, axis=1) if self.direction_encoding == "stereographic" \
                else self.direction_features(*dirs)  # [N, F]
            h = _mlp(self.layers[:n_net], feats).reshape(-1, m + 1, 3)
            c = _mlp(self.layers[n_net:], lat) if len(self.layers) > n_net else lat  # [N, M]
            x = h[:, 0] + np.einsum("nm,nmc->nc", c, h[:, 1:]) / np.float32(np.sqrt(m))
        return self.preprocessing.inverse(x.astype(np.float32))


def _mlp(layers, x: np.ndarray) -> np.ndarray:
    """(weight [out, in], bias [out]) layers with a ReLU after all but the last, on x."""
    for n, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if n < len(layers) - 1:
            x = np.maximum(x, 0)
    return x


# ----------------------------------------------------------------------------- layout
def pack_latent_layers(latents: np.ndarray) -> np.ndarray:
    """(H, W, k) -> [L, H, W, 4] float32 with L = ceil(k / 4), zero padded."""
    from .export.latent_formats import pack_layers  # not at import: export imports us

    return pack_layers(np.asarray(latents, np.float32))


def unpack_latent_layers(layers: np.ndarray, k: int) -> np.ndarray:
    """[L, H, W, 4] -> (H, W, k)."""
    from .export.latent_formats import unpack_layers

    return unpack_layers(layers, k)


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
    _check_decoder_kind(m, mpath)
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


def _check_decoder_kind(m: dict, mpath: Path) -> None:
    """``decoder_kind`` (absent: the concatenating MLP), the direction encoding, and a
    basis decoder's ``basis_size`` and layer parts."""
    from .model.decoder import (
        DIRECTION_ENCODINGS,
        MAX_DIRECTION_FREQUENCIES,
        is_direction_frequency_count,
    )

    kind = m.get("decoder_kind", "mlp")
    if kind not in ("mlp", "basis"):
        raise UnibtfError(f"{mpath}: decoder_kind must be 'mlp' or 'basis', got {kind!r:.40}")
    enc = m.get("direction_encoding", "stereographic")
    if not isinstance(enc, str) or enc not in DIRECTION_ENCODINGS:
        raise UnibtfError(f"{mpath}: direction_encoding must be one of "
                          f"{sorted(DIRECTION_ENCODINGS)}, got {enc!r:.40}")
    if enc != "stereographic":
        freq = m.get("direction_frequencies")
        if not is_direction_frequency_count(freq):
            raise UnibtfError(f"{mpath}: direction_frequencies must be an integer in "
                              f"[0, {MAX_DIRECTION_FREQUENCIES}] "
                              f"for the {enc!r} encoding, got {freq!r:.40}")
        if kind != "basis":
            raise UnibtfError(f"{mpath}: the concatenating 'mlp' decoder takes only the "
                              f"'stereographic' direction encoding, not {enc!r}")
    if kind == "basis":
        _count(m.get("basis_size"), "basis_size", mpath)
        parts = [layer.get("part") for layer in m["layers"]]
        n_net = parts.count("basis")
        if not n_net or parts != ["basis"] * n_net + ["coefficients"] * (len(parts) - n_net):
            raise UnibtfError(f"{mpath}: a basis decoder's layers must be of part 'basis', "
                              f"then 'coefficients', got {parts!r:.80}")


def load_material_package(path: str | os.PathLike) -> MaterialPackage:
    """Read a package folder written by `export_material`; sizes and checksums checked."""
    path = Path(path)
    m = _read_manifest(path)
    _check_manifest_fields(m, path / "package.json")
    h, w, k, n_layers = (int(m[key]) for key in ("height", "width", "latent_size", "latent_layers"))
    if n_layers != (k + 3) // 4:
        raise UnibtfError(f"{path / 'package.json'}: {n_layers} latent layers for k = {k}")
    latents, latent_file = _read_latents(path, m, h, w, k)
    n_weights = sum(l["in"] * l["out"] + l["out"] for l in m["layers"])
    blob = _read_floats(path, "decoder.bin", m, n_weights, "<f4")
    layers = []
    for i, l in enumerate(m["layers"]):
        wo, bo = int(l["weight_offset"]), int(l["bias_offset"])
        chained = i and l.get("part") == m["layers"][i - 1].get("part")
        if wo + l["in"] * l["out"] > len(blob) or bo + l["out"] > len(blob) \
                or (chained and l["in"] != m["layers"][i - 1]["out"]):
            raise UnibtfError(f"{path / 'package.json'}: layers[{i}] does not fit decoder.bin "
                              f"({len(blob)} floats) or its previous layer")
        layers.append((blob[wo:wo + l["in"] * l["out"]].reshape(l["out"], l["in"]).copy(),
                       blob[bo:bo + l["out"]].copy()))
    if m.get("decoder_kind", "mlp") == "basis":
        _check_basis_layers(m, layers, k, path / "package.json")
    elif layers[0][0].shape[1] != k + 4 or layers[-1][0].shape[0] != 3:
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
    latents = check_latent_values(latents, path / latent_file)
    return MaterialPackage(path, m, latents, layers, pre, refs)


def _check_basis_layers(m: dict, layers: list, k: int, mpath: Path) -> None:
    """A basis decoder's layer shapes: the basis MLP F -> 3 (M + 1) (F the direction
    features of its encoding: 4 for the stereographic one), the coefficient MLP k -> M
    (or none, with M = k)."""
    from .model.decoder import direction_feature_count

    size = int(m["basis_size"])
    enc = m.get("direction_encoding", "stereographic")
    inputs = direction_feature_count(enc, m.get("direction_frequencies", 0))
    n_net = sum(1 for r in m["layers"] if r.get("part") == "basis")
    net, coef = layers[:n_net], layers[n_net:]
    if net[0][0].shape[1] != inputs or net[-1][0].shape[0] != 3 * (size + 1):
        words = "" if enc == "stereographic" else \
            f" (the {enc!r} encoding's, L = {m.get('direction_frequencies')})"
        raise UnibtfError(f"{mpath}: the basis MLP's layers do not take {inputs} inputs"
                          f"{words} to 3 (M + 1) = {3 * (size + 1)} outputs (M = {size})")
    if coef and (coef[0][0].shape[1] != k or coef[-1][0].shape[0] != size):
        raise UnibtfError(f"{mpath}: the coefficient MLP's layers do not take the k = {k} "
                          f"latent channels to M = {size} coefficients")
    if not coef and size != k:
        raise UnibtfError(f"{mpath}: basis_size {size} must equal k = {k} without a "
                          "coefficient MLP (c = latent)")


def _read_latents(path: Path, m: dict, h: int, w: int, k: int) -> tuple[np.ndarray, str]:
    """The package's latent maps (H, W, k) float32 and the file they came from: the file
    of its ``latent_format`` record, or latents_f32.bin in a package without one."""
    from .export.latent_formats import decode_latents, latent_format

    record = m.get("latent_format")
    if record is None:  # written before latent formats: float32 layers (and a half copy)
        count = (k + 3) // 4 * h * w * 4
        f32 = _read_floats(path, "latents_f32.bin", m, count, "<f4")
        return unpack_latent_layers(f32.reshape(-1, h, w, 4), k), "latents_f32.bin"
    mpath = path / "package.json"
    if not isinstance(record, dict):
        raise UnibtfError(f"{mpath}: 'latent_format' must be an object")
    try:
        fmt = latent_format(record.get("name"))
    except UnibtfError as e:
        raise UnibtfError(f"{mpath}: latent_format: {e}") from None
    if record.get("file") != fmt.file:
        raise UnibtfError(f"{mpath}: latent_format.file must be {fmt.file!r} for {fmt.name}, "
                          f"got {record.get('file')!r:.60}")
    if (record.get("height"), record.get("width"), record.get("latent_size")) != (h, w, k):
        raise UnibtfError(f"{mpath}: latent_format sizes do not match the package's "
                          f"{h} x {w} x {k}")
    total = fmt.total_bytes(h, w, k)
    data = _read_floats(path, fmt.file, m, total, "u1").tobytes()
    return decode_latents(data, record, path / fmt.file), fmt.file
