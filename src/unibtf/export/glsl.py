"""The decoder as GLSL ES 3.0: a generated shader function plus its weight texture.

`generate_glsl(codec)` returns the source of a GLSL ES 3.0 fragment-shader fragment that
defines

- ``unibtf_lookup_latent(sampler2DArray latents, vec2 uv, out vec4 z[UNIBTF_LAYERS])``: the
  latent lookup of `unibtf.render.texture.lookup_bilinear` (u along columns, v along rows
  with row 0 at the top, texel centres at (j + 0.5) / W, bilinear, repeat wrap) done by
  hand with 4 ``texelFetch`` per layer, so that it is exact on every GPU (hardware
  bilinear weights are low precision, and RGBA32F needs an extension to be filtered);
- ``unibtf_decode_preprocessed(vec4 z[..], vec2 light_s, vec2 view_s) -> vec3``: the
  decoder MLP in the model's value space, on the stereographic light and view (a basis
  decoder's other direction encodings compute their features inside);
- ``unibtf_decode(vec4 z[..], vec3 light, vec3 view) -> vec3``: stereographic inputs,
  the MLP and the inverse preprocessing, i.e. linear RGB, as `UniversalCodec.decode`.

The weights are read from one RGBA32F texture, ``uniform highp sampler2D
unibtf_weights``, built by `decoder_weight_texture`: every layer is padded to multiples
of 4 (zeros: the padded activations stay exactly 0 through ReLU) and stored as 4 x 4
blocks, one block = 4 consecutive texels, texel r of block (o, i) holding
``W[4o + r, 4i : 4i + 4]``; then ``out / 4`` texels of bias. Texel t lies at
``(t % width, t / width)``. 37.8k weights do not fit in uniforms portably (WebGL2
guarantees 224 vec4 uniforms, and 16 KB per uniform block, less than a layer), a texture
does.

The basis decoder (``decoder_kind = "basis"``, `unibtf.model.basis_decoder`): the same
three functions, ``unibtf_decode_preprocessed`` running the basis MLP on the direction
features, the coefficient MLP on the latent (or c = z when ``basis_size`` is 0) and
returning ``h_0 + (1 / sqrt M) sum_j c_j h_j``. The features are computed in the shader
from (s(light), s(view)), exactly as `unibtf.model.decoder.direction_features` (every
``direction_encoding``; docs/method.md "Direction features"): the stereographic one vec4
(s(light), s(view)); ``fourier`` with L frequencies that vec4, then sin and cos of
2^j pi times it (1 + 2L vec4s); ``half`` the two vec4s (s(light), s(view)) and
(s(h), s(d)) of the half and difference vectors (``unibtf_half_difference``), then their
sin and cos (2 (1 + 2L) vec4s: 40 inputs at L = 2), all sines and cosines from
``unibtf_sincospi`` (`_sincospi_glsl`: float32-accurate, where GPUs' built-in sin / cos
need not be). Its texture (`decoder_layout` names
the parts): the basis MLP's layers, the first of F inputs (F = 4 for the stereographic
encoding), the last with its 3 (M + 1) outputs stored one basis function per 4 rows
(row 4j + c holds output 3j + c, row 4j + 3 zeros, so that basis function j is
``h[j].rgb``); then the coefficient MLP's, the first taking the latent padded to 4L
inputs. Each layer's record says its ``part`` (``"basis"`` or ``"coefficients"``). The
concatenating MLP takes only the stereographic encoding (`require_consumable`).
"""

from __future__ import annotations

import math

import numpy as np

from ..model.decoder import require_consumable

__all__ = ["generate_glsl", "decoder_weight_texture", "decoder_layer_arrays",
           "decoder_layout", "direction_encoding_of", "WEIGHT_TEXTURE_WIDTH"]

WEIGHT_TEXTURE_WIDTH = 1024
"""Width in texels of the weight texture (well under the 4096 every WebGL2 GPU offers)."""


def _pad4(n: int) -> int:
    return (n + 3) // 4 * 4


def decoder_layer_arrays(codec) -> list[tuple[np.ndarray, np.ndarray]]:
    """The decoder's Linear layers as float32 (weight [out, in], bias [out]) pairs."""
    require_consumable(codec.decoder, "the GLSL / material-package export")
    return [(l.weight.detach().cpu().numpy().astype(np.float32),
             l.bias.detach().cpu().numpy().astype(np.float32))
            for l in codec.decoder.linear_layers()]


def decoder_layout(codec) -> tuple[int, int] | None:
    """None for the concatenating MLP; for the basis decoder (M = its basis size, the
    number of Linear layers of its basis MLP, which come first in `decoder_layer_arrays`;
    the coefficient MLP's follow, if any)."""
    dec = codec.decoder
    if getattr(dec, "kind", "mlp") != "basis":
        return None
    return int(dec.basis_size), sum(1 for m in dec.net if hasattr(m, "weight"))


def direction_encoding_of(codec) -> tuple[str, int]:
    """(``direction_encoding``, L = ``direction_frequencies``) of the codec's decoder: the
    direction features that the GLSL, the package's readers and the Mitsuba plugin compute
    (L is unused by the stereographic encoding)."""
    dec = codec.decoder
    return (str(getattr(dec, "direction_encoding", "stereographic")),
            int(getattr(dec, "direction_frequencies", 0)))


def _padded_layer_dims(layers, latent_size: int, basis=None) -> list[tuple[int, int]]:
    """(in, out) of each layer after padding: the first layer's input is the latent
    padded to 4L channels followed by one vec4 (s(light), s(view)). The basis decoder
    (``basis`` = `decoder_layout`): the basis MLP's first layer takes the F direction
    features (4, 4 (1 + 2L) or 8 (1 + 2L): a multiple of 4), its last gives 4 (M + 1)
    rows; the coefficient MLP's first takes the latent's 4L."""
    if basis is not None:
        m, n_net = basis
        dims = []
        for n, (w, _) in enumerate(layers):
            out_f, in_f = w.shape
            in_p = _pad4(latent_size) if n == n_net else _pad4(in_f)
            dims.append((in_p, 4 * (m + 1) if n == n_net - 1 else _pad4(out_f)))
        return dims
    dims = []
    for n, (w, _) in enumerate(layers):
        out_f, in_f = w.shape
        in_p = _pad4(latent_size) + 4 if n == 0 else _pad4(in_f)
        dims.append((in_p, _pad4(out_f)))
    return dims


def decoder_weight_texture(layers, latent_size: int, width: int = WEIGHT_TEXTURE_WIDTH,
                           basis: tuple[int, int] | None = None
                           ) -> tuple[np.ndarray, list[dict]]:
    """Pack (weight [out, in], bias [out]) layers -> (texture [rows, width, 4] float32,
    per-layer {in, out, in_padded, out_padded, weight_texel, bias_texel}); for the basis
    decoder (``basis`` = `decoder_layout`) each record adds its ``part``."""
    k, k4 = latent_size, _pad4(latent_size)
    blocks: list[np.ndarray] = []
    info: list[dict] = []
    offset = 0
    dims = _padded_layer_dims(layers, k, basis)
    for n, ((w, b), (in_p, out_p)) in enumerate(zip(layers, dims)):
        out_f, in_f = w.shape
        wp = np.zeros((out_p, in_p), np.float32)
        bp = np.zeros(out_p, np.float32)
        if basis is not None and n == basis[1] - 1:  # output 3j + c -> row 4j + c
            rows = 4 * (np.arange(out_f) // 3) + np.arange(out_f) % 3
            wp[rows, :in_f] = w
            bp[rows] = b
        elif n == 0 and basis is None:  # latent channels, zero padding to k4, then 4 directions
            wp[:out_f, :k] = w[:, :k]
            wp[:out_f, k4:k4 + 4] = w[:, k:k + 4]
            bp[:out_f] = b
        else:
            wp[:out_f, :in_f] = w
            bp[:out_f] = b
        # [out_p/4, in_p/4, 4 rows, 4 cols]: block (o, i), texel r = W[4o + r, 4i:4i+4]
        tiles = wp.reshape(out_p // 4, 4, in_p // 4, 4).transpose(0, 2, 1, 3)
        blocks += [tiles.reshape(-1, 4), bp.reshape(-1, 4)]
        n_w = out_p * in_p // 4
        info.append({"in": int(in_f), "out": int(out_f), "in_padded": in_p,
                     "out_padded": out_p, "weight_texel": offset, "bias_texel": offset + n_w})
        if basis is not None:
            info[-1]["part"] = "basis" if n < basis[1] else "coefficients"
        offset += n_w + out_p // 4
    flat = np.concatenate(blocks)  # [texels, 4]
    rows = (len(flat) + width - 1) // width
    tex = np.zeros((rows * width, 4), np.float32)
    tex[:len(flat)] = flat
    return tex.reshape(rows, width, 4), info


def generate_glsl(codec, width: int = WEIGHT_TEXTURE_WIDTH) -> str:
    """GLSL ES 3.0 source of the decoder for ``codec`` (see the module docstring).

    The source has no ``#version`` line and no ``precision`` statement: the including
    shader supplies them (``#version 300 es`` / ``precision highp float;``).
    """
    layers = decoder_layer_arrays(codec)
    basis = decoder_layout(codec)
    _, info = decoder_weight_texture(layers, codec.latent_size, width, basis)
    pre = codec.preprocessing
    k = codec.latent_size
    n_layers = _pad4(k) // 4
    widest = max(max(d["in_padded"], d["out_padded"]) for d in info) // 4
    lines = [
        (f"// unibtf decoder, generated by unibtf.export.glsl for k = {k}, layers "
         + " -> ".join([str(info[0]["in"])] + [str(d["out"]) for d in info])
         + ".") if basis is None else
        (f"// unibtf basis decoder, generated by unibtf.export.glsl for k = {k}, M = {basis[0]}: "
         "basis MLP " + " -> ".join([str(info[0]["in"])]
                                    + [str(d["out"]) for d in info[:basis[1]]])
         + ("" if len(info) == basis[1] else ", coefficient MLP " + " -> ".join(
             [str(info[basis[1]]["in"])] + [str(d["out"]) for d in info[basis[1]:]]))
         + f"; direction features {_encoding_words(*direction_encoding_of(codec))}."),
        "// Weight texture layout: see unibtf/export/glsl.py (4x4 blocks of 4 texels, then bias).",
        f"#define UNIBTF_LATENT_SIZE {k}",
        f"#define UNIBTF_LAYERS {n_layers}",
        f"#define UNIBTF_WEIGHT_WIDTH {width}",
        f"#define UNIBTF_WIDEST {widest}",
        "uniform highp sampler2D unibtf_weights;",
        "",
        "highp vec4 unibtf_w(int t) {",
        "    return texelFetch(unibtf_weights, "
        "ivec2(t % UNIBTF_WEIGHT_WIDTH, t / UNIBTF_WEIGHT_WIDTH), 0);",
        "}",
        "",
        "// Bilinear, repeat-wrapped latent lookup matching unibtf.render.texture.lookup_bilinear:",
        "// u along columns, v along rows with row 0 (the first row uploaded) at the top.",
        "void unibtf_lookup_latent(highp sampler2DArray latents, highp vec2 uv,",
        "                          out highp vec4 z[UNIBTF_LAYERS]) {",
        "    ivec3 size = textureSize(latents, 0);",
        "    highp float x = uv.x * float(size.x) - 0.5;",
        "    highp float y = (1.0 - uv.y) * float(size.y) - 0.5;",
        "    highp float fx0 = floor(x), fy0 = floor(y);",
        "    highp float fx = x - fx0, fy = y - fy0;",
        "    // repeat wrap on floats: GLSL's % is undefined for negative operands",
        "    highp float w = float(size.x), hgt = float(size.y);",
        "    int x0 = clamp(int(fx0 - w * floor(fx0 / w)), 0, size.x - 1);",
        "    int y0 = clamp(int(fy0 - hgt * floor(fy0 / hgt)), 0, size.y - 1);",
        "    int x1 = (x0 + 1) % size.x, y1 = (y0 + 1) % size.y;",
        "    for (int l = 0; l < UNIBTF_LAYERS; ++l) {",
        "        highp vec4 a = texelFetch(latents, ivec3(x0, y0, l), 0);",
        "        highp vec4 b = texelFetch(latents, ivec3(x1, y0, l), 0);",
        "        highp vec4 c = texelFetch(latents, ivec3(x0, y1, l), 0);",
        "        highp vec4 d = texelFetch(latents, ivec3(x1, y1, l), 0);",
        "        highp vec4 top = a * (1.0 - fx) + b * fx;",
        "        highp vec4 bot = c * (1.0 - fx) + d * fx;",
        "        z[l] = top * (1.0 - fy) + bot * fy;",
        "    }",
        "}",
        "",
    ] + (_mlp_body(info) if basis is None
         else _basis_body(info, basis, n_layers, *direction_encoding_of(codec))) + [
        "",
        "// Preprocessed -> linear RGB: exp(y * sigma + mu) - eps.",
        "highp vec3 unibtf_postprocess(highp vec3 y) {",
        f"    return exp(y * {_glsl_float(pre.sigma)} + {_glsl_float(pre.mu)}) "
        f"- {_glsl_float(pre.eps)};",
        "}",
        "",
        "// Stereographic s(d) = (d.x, d.y) / (1 + d.z) of a unit vector in the upper hemisphere.",
        "highp vec2 unibtf_stereographic(highp vec3 d) { return d.xy / (1.0 + d.z); }",
        "",
        "// latent + light + view (unit vectors, local frame, z = normal) -> linear RGB.",
        "highp vec3 unibtf_decode(highp vec4 z[UNIBTF_LAYERS], highp vec3 light, "
        "highp vec3 view) {",
        "    return unibtf_postprocess(unibtf_decode_preprocessed(z, unibtf_stereographic(light),",
        "                                                         unibtf_stereographic(view)));",
        "}",
        "",
    ]
    return "\n".join(lines)


def _layer_lines(n: int, d: dict, src: str, dst: str, last: bool) -> list[str]:
    """GLSL of one padded layer (record ``d`` of `decoder_weight_texture`): vec4 arrays
    ``src`` -> ``dst``, ReLU unless ``last``."""
    return [
        f"    // layer {n}: {d['in']} -> {d['out']}" + ("" if last else ", ReLU"),
        f"    for (int o = 0; o < {d['out_padded'] // 4}; ++o) {{",
        f"        highp vec4 acc = unibtf_w({d['bias_texel']} + o);",
        f"        int t = {d['weight_texel']} + o * {d['in_padded']};",
        f"        for (int i = 0; i < {d['in_padded'] // 4}; ++i) {{",
        f"            highp vec4 x = {src}[i];",
        "            acc += vec4(dot(unibtf_w(t), x), dot(unibtf_w(t + 1), x),",
        "                        dot(unibtf_w(t + 2), x), dot(unibtf_w(t + 3), x));",
        "            t += 4;",
        "        }",
        f"        {dst}[o] = " + ("acc;" if last else "max(acc, vec4(0.0));"),
        "    }",
    ]


def _mlp_body(info: list[dict]) -> list[str]:
    """``unibtf_decode_preprocessed`` of the concatenating MLP."""
    lines = [
        "// Decoder MLP: (latent, s(light), s(view)) -> preprocessed RGB.",
        "highp vec3 unibtf_decode_preprocessed(highp vec4 z[UNIBTF_LAYERS], highp vec2 light_s,",
        "                                      highp vec2 view_s) {",
        "    highp vec4 a[UNIBTF_WIDEST];",
        "    highp vec4 h[UNIBTF_WIDEST];",
        "    for (int i = 0; i < UNIBTF_LAYERS; ++i) a[i] = z[i];",
        "    a[UNIBTF_LAYERS] = vec4(light_s, view_s);",
    ]
    for n, d in enumerate(info):
        src, dst = ("a", "h") if n % 2 == 0 else ("h", "a")
        lines += _layer_lines(n, d, src, dst, n == len(info) - 1)
    out_arr = "h" if len(info) % 2 == 1 else "a"
    return lines + [f"    return {out_arr}[0].rgb;", "}"]


def _encoding_words(encoding: str, frequencies: int) -> str:
    """The direction encoding as the generated source's first line names it."""
    if encoding == "stereographic":
        return "stereographic (s(light), s(view))"
    return f"{encoding}, L = {frequencies} (docs/method.md \"Direction features\")"


_HALF_DIFFERENCE_GLSL = [
    "// Inverse stereographic: the unit vector d of the upper hemisphere with s(d) = s.",
    "highp vec3 unibtf_unit(highp vec2 s) {",
    "    highp float r2 = s.x * s.x + s.y * s.y;",
    "    return vec3(2.0 * s, 1.0 - r2) / (1.0 + r2);",
    "}",
    "",
    "// (s(h), s(d)) of the half vector h and the difference vector d (the light in the",
    "// frame where h is the pole: rotated by -phi_h about z, then by -theta_h about y),",
    "// as unibtf.model.decoder._half_difference, with its guards.",
    "highp vec4 unibtf_half_difference(highp vec2 light_s, highp vec2 view_s) {",
    "    highp vec3 l = unibtf_unit(light_s);",
    "    highp vec3 h = l + unibtf_unit(view_s);",
    "    h = h / max(sqrt(h.x * h.x + h.y * h.y + h.z * h.z), 1e-12);",
    "    highp float r = sqrt(h.x * h.x + h.y * h.y);  // sin theta_h",
    "    highp vec2 cs = r > 1e-9 ? h.xy / r : vec2(1.0, 0.0);  // (cos phi_h, sin phi_h)",
    "    highp vec2 p = vec2(cs.x * l.x + cs.y * l.y, cs.x * l.y - cs.y * l.x);",
    "    highp vec3 d = vec3(h.z * p.x - r * l.z, p.y, r * p.x + h.z * l.z);",
    "    return vec4(h.xy / (1.0 + h.z), d.xy / max(1.0 + d.z, 1e-6));",
    "}",
    "",
]
"""GLSL of `unibtf.model.decoder._half_difference` (before the ``half`` decoder's body)."""


def _sincospi_glsl() -> list[str]:
    """GLSL of ``unibtf_sincospi(t, out s, out c)``: sin(pi t) and cos(pi t) of every
    component to float32 rounding, on every GPU. The built-in sin / cos are not (GLSL ES
    leaves their precision open): headless chromium's (SwiftShader) err by up to 1.9e-4
    (measured; cos by 1.6e-4 already at |angle| <= 0.1), which a random basis MLP turned
    into 1e-3 in RGB. t is reduced exactly to r = t - q / 2, |r| <= 1/4 (q the
    nearest multiple of a quarter turn; Sterbenz), then Taylor polynomials in r of degree
    11 and 10 (truncation below 1e-10 at |pi r| <= pi / 4), then the quadrant q mod 4."""
    sin_c = [math.pi ** (2 * n + 1) * (-1) ** n / math.factorial(2 * n + 1) for n in range(6)]
    cos_c = [math.pi ** (2 * n) * (-1) ** n / math.factorial(2 * n) for n in range(1, 6)]

    def horner(coeffs: list[float]) -> str:
        out = _glsl_float(coeffs[-1])
        for c in reversed(coeffs[:-1]):
            out = f"{_glsl_float(c)} + r2 * ({out})"
        return out

    return [
        "// sin(pi t), cos(pi t) per component, to float32 rounding on every GPU (the",
        "// built-in sin / cos are approximations: SwiftShader's err by 2e-4).",
        "void unibtf_sincospi(highp vec4 t, out highp vec4 s, out highp vec4 c) {",
        "    highp vec4 q = floor(2.0 * t + 0.5);  // the nearest quarter turn",
        "    highp vec4 r = t - 0.5 * q;  // exact, |r| <= 1/4",
        "    highp vec4 r2 = r * r;",
        f"    highp vec4 sr = r * ({horner(sin_c)});",
        f"    highp vec4 cr = 1.0 + r2 * ({horner(cos_c)});",
        "    ivec4 k = ivec4(q) & 3;  // q mod 4, negative q included (two's complement)",
        "    bvec4 odd = equal(k & 1, ivec4(1));",
        "    s = mix(sr, cr, odd);",
        "    s = mix(s, -s, greaterThanEqual(k, ivec4(2)));  // quarter turns 2, 3",
        "    c = mix(cr, sr, odd);",
        "    c = mix(c, -c, equal((k + 1) & 2, ivec4(2)));  // quarter turns 1, 2",
        "}",
        "",
    ]


def _direction_lines(encoding: str, frequencies: int) -> list[str]:
    """GLSL filling ``a[0 ..]`` with the direction features of ``encoding`` (the order of
    `unibtf.model.decoder.direction_features`: the c = 1 or 2 vec4s of coordinates x, then
    per frequency j the c vec4s sin(2^j pi x) and the c of cos(2^j pi x), as
    ``unibtf_sincospi`` of 2^j x, an exact product)."""
    lines = ["    a[0] = vec4(light_s, view_s);"]
    if encoding == "stereographic":
        return lines
    if encoding == "half":
        lines.append("    a[1] = unibtf_half_difference(light_s, view_s);")
    c = 2 if encoding == "half" else 1
    for j in range(int(frequencies)):
        for i in range(c):
            lines.append(f"    unibtf_sincospi({_glsl_float(2.0 ** j)} * a[{i}], "
                         f"a[{c + 2 * j * c + i}], a[{c + 2 * j * c + c + i}]);")
    return lines


def _basis_body(info: list[dict], basis: tuple[int, int], n_latent: int,
                encoding: str = "stereographic", frequencies: int = 0) -> list[str]:
    """``unibtf_decode_preprocessed`` of the basis decoder: the direction features of
    ``encoding`` (`_direction_lines`), the basis MLP on them (arrays a / h, basis function
    j = its output's [j].rgb), the coefficient MLP on the latent (arrays p / q; c = z
    without one), then h_0 + sum_j c_j h_j / sqrt M."""
    m, n_net = basis
    lines = (_HALF_DIFFERENCE_GLSL if encoding == "half" else []) + (
        _sincospi_glsl() if encoding != "stereographic" and frequencies else []) + [
        "// Basis decoder: h(direction features of s(light), s(view)) -> M + 1 RGB basis",
        "// functions, coefficients c(latent);",
        "// preprocessed RGB = h_0 + (1 / sqrt M) sum_j c_j h_j.",
        "highp vec3 unibtf_decode_preprocessed(highp vec4 z[UNIBTF_LAYERS], highp vec2 light_s,",
        "                                      highp vec2 view_s) {",
        "    highp vec4 a[UNIBTF_WIDEST];",
        "    highp vec4 h[UNIBTF_WIDEST];",
    ] + _direction_lines(encoding, frequencies)
    for n, d in enumerate(info[:n_net]):
        src, dst = ("a", "h") if n % 2 == 0 else ("h", "a")
        lines += _layer_lines(n, d, src, dst, n == n_net - 1)
    hb = "h" if n_net % 2 == 1 else "a"
    coef = info[n_net:]
    if coef:
        lines += ["    highp vec4 p[UNIBTF_WIDEST];", "    highp vec4 q[UNIBTF_WIDEST];",
                  f"    for (int i = 0; i < {n_latent}; ++i) p[i] = z[i];"]
        for j, d in enumerate(coef):
            src, dst = ("p", "q") if j % 2 == 0 else ("q", "p")
            lines += _layer_lines(n_net + j, d, src, dst, j == len(coef) - 1)
        c = "q" if len(coef) % 2 == 1 else "p"
    else:
        c = "z"
    lines.append("    highp vec3 y = vec3(0.0);")
    for j in range(m):
        lines.append(f"    y += {c}[{j // 4}].{'xyzw'[j % 4]} * {hb}[{j + 1}].rgb;")
    return lines + [f"    return {hb}[0].rgb + y * {_glsl_float(1.0 / np.sqrt(m))};", "}"]


def _glsl_float(x: float) -> str:
    s = repr(float(np.float32(x)))
    return s if ("." in s or "e" in s) else s + ".0"
