"""The `unibtf` Mitsuba 3 BSDF: a neural material (latent maps + the universal decoder).

Importing this module needs Mitsuba 3 with the ``llvm_ad_rgb`` variant set (import it
through `unibtf.render.mitsuba`, which sets the variant and says why when it cannot).
It defines `NeuralBtfBSDF` and registers it as the Mitsuba plugin ``unibtf``.

This is the one place where Mitsuba's ``wi``/``wo`` become the BTF's view/light: in
radiance mode (camera paths, Mitsuba's ``path`` integrator) ``si.wi`` is the view and
``wo`` the light. BTFs are not reciprocal; in importance mode (light paths) the two
are swapped for ``eval`` and the sampling falls back to cosine sampling.

Both decoder kinds run: the concatenating MLP (one ``drjit.nn`` network on the latent,
s(light), s(view)) and the basis decoder (`unibtf.model.basis_decoder`: a network on
the direction features of s(light), s(view) giving the M + 1 RGB basis functions, the
coefficient network on the latent or c = z, and ``h_0 + (1 / sqrt M) sum_j c_j h_j``).
The basis decoder takes every direction encoding: `direction_features` computes
`unibtf.model.decoder.direction_features` in Dr.Jit (docs/method.md "Direction
features"); the concatenating MLP only the stereographic one.
"""

from __future__ import annotations

import math
from pathlib import Path

import drjit as dr
import drjit.nn as nn
import mitsuba as mi
import numpy as np

from .mitsuba_sampling import LightTable, mixture_pdf, mixture_sample, table_directions

__all__ = ["NeuralBtfBSDF", "decoder_properties", "direction_features", "load_latents"]


def decoder_properties(codec) -> dict:
    """Plugin properties that carry a codec's decoder: weights as tensors, preprocessing
    and (other than stereographic) its direction encoding."""
    from ..model.decoder import require_consumable

    dec = codec.decoder
    require_consumable(dec, "the Mitsuba plugin")
    layers = [(l.weight.detach().cpu().numpy(), l.bias.detach().cpu().numpy())
              for l in dec.linear_layers()]
    basis = None
    if getattr(dec, "kind", "mlp") == "basis":
        basis = (int(dec.basis_size), sum(1 for m in dec.net if hasattr(m, "weight")))
    return _layer_properties(layers, codec.preprocessing, basis,
                             (dec.direction_encoding, dec.direction_frequencies))


def _layer_properties(layers, pre, basis: tuple[int, int] | None = None,
                      encoding: tuple[str, int] = ("stereographic", 0)) -> dict:
    """[(weight [out, in], bias [out]), ...] + LogStandardize -> plugin properties; a
    basis decoder's ``basis`` = (M, how many of the layers are the basis MLP's, first);
    ``encoding`` = (direction encoding, L), given as properties unless stereographic."""
    props: dict = {"decoder_layers": len(layers)}
    if basis is not None:
        props.update(decoder_basis_size=int(basis[0]), decoder_basis_layers=int(basis[1]))
    if encoding[0] != "stereographic":
        props.update(decoder_direction_encoding=str(encoding[0]),
                     decoder_direction_frequencies=int(encoding[1]))
    for i, (w, b) in enumerate(layers):
        # one (in + 1, out) tensor per layer, [weight^T; bias]: a tensor whose first
        # dimension is 3 makes Mitsuba's parser try (and loudly fail) to read a colour
        wb = np.concatenate(
            [np.asarray(w, np.float32).T, np.asarray(b, np.float32).reshape(1, -1)], axis=0
        )
        props[f"decoder_layer_{i}"] = mi.TensorXf(np.ascontiguousarray(wb))
    props.update(pre_eps=float(pre.eps), pre_mu=float(pre.mu), pre_sigma=float(pre.sigma))
    return props


def load_latents(path: str) -> np.ndarray:
    """Latent maps (H, W, k) float32 from ``.npy`` or a multi-channel ``.exr`` (channels
    in sorted-name order, the order `unibtf` writes them with zero-padded indices)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such latent file")
    if p.suffix == ".npy":
        lat = np.load(p, allow_pickle=False)
    elif p.suffix == ".exr":
        bmp = mi.Bitmap(str(p))
        lat = np.array(bmp, copy=True)
        if lat.ndim == 2:
            lat = lat[..., None]
    else:
        raise ValueError(f"{p}: latent maps must be .npy or .exr")
    if lat.dtype.kind not in "fiu":
        raise ValueError(f"{p}: latent maps must hold numbers, got dtype {lat.dtype}")
    lat = np.asarray(lat, dtype=np.float32)
    if lat.ndim != 3:
        raise ValueError(f"{p}: latent maps must be (H, W, k), got shape {lat.shape}")
    from ..latent_io import check_latent_values

    return check_latent_values(lat, p)


class NeuralBtfBSDF(mi.BSDF):
    """Neural BTF material (plugin ``unibtf``).

    Parameters (plugin properties):

    - ``latents``: the latent maps, a ``mi.TensorXf`` (H, W, k), or a path (``.npy``,
      ``.exr``). Row 0 is the top of the map (largest v), as everywhere in unibtf.
    - ``material``: path of a material package folder (written by `unibtf.export.package`,
      read by `unibtf.package_io`): latents and decoder together (an explicit ``latents``
      overrides the package's).
    - the decoder: either ``model`` (path of a codec ``.safetensors``/``.json``) or the
      tensors of `decoder_properties` (``decoder_layers``, ``decoder_layer_{i}``
      = [weight^T; bias] (in + 1, out), ``pre_eps``, ``pre_mu``, ``pre_sigma``; a basis
      decoder adds ``decoder_basis_size`` M and ``decoder_basis_layers``, the number of
      its first layers that form the basis MLP, the rest the coefficient MLP, and for a
      direction encoding other than the stereographic one ``decoder_direction_encoding``
      (``"fourier"``, ``"half"``) and ``decoder_direction_frequencies`` L).
    - ``tiling_u``, ``tiling_v`` (float, 1): uv multipliers before the lookup.
    - ``flip_v`` (bool, true): the shape's Mitsuba uv has v pointing down the image, as
      Mitsuba's OBJ/PLY loaders store it (they write 1 - v of the file); set false for
      shapes whose uv v points up (Mitsuba's built-in ``rectangle``).
    - ``includes_cosine`` (bool, true): the decoded values already hold the light
      cosine (BTF convention), so ``eval`` returns them as they are; otherwise ``eval``
      returns value * cos(light).
    - ``table_weight`` (float, 0.75): probability of sampling the light table (the rest
      is cosine sampling; 0 = cosine only). ``table_views`` (8) x ``table_views`` view
      nodes, ``table_lights`` (32) x ``table_lights`` light nodes.

    Dict example::

        {"type": "unibtf", "latents": mi.TensorXf(lat), **decoder_properties(codec),
         "tiling_u": 2.0, "tiling_v": 2.0, "includes_cosine": True}

    ``traverse`` exposes ``latents`` (the (H, W, k) tensor): assign a new tensor and call
    ``params.update()`` to swap materials without reloading the scene; the sampling table
    is rebuilt for the new mean latent.
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self._load_decoder(props)
        lat = props.get("latents")
        if isinstance(lat, str):
            lat = mi.TensorXf(load_latents(lat))
        elif not isinstance(lat, mi.TensorXf):
            raise ValueError(
                "unibtf BSDF: property 'latents' (TensorXf (H, W, k) or a path) is required"
            )
        if lat.ndim != 3 or lat.shape[2] != self.latent_size:
            raise ValueError(f"unibtf BSDF: latents must be (H, W, {self.latent_size}) for this "
                             f"decoder, got {tuple(lat.shape)}")
        self.latents = lat
        self.tiling_u = float(props.get("tiling_u", 1.0))
        self.tiling_v = float(props.get("tiling_v", 1.0))
        self.flip_v = bool(props.get("flip_v", True))
        self.includes_cosine = bool(props.get("includes_cosine", True))
        self.table_weight = float(props.get("table_weight", 0.75))
        if not 0.0 <= self.table_weight < 1.0:
            raise ValueError(
                f"unibtf BSDF: table_weight must be in [0, 1), got {self.table_weight}"
            )
        self.table_views = int(props.get("table_views", 8))
        self.table_lights = int(props.get("table_lights", 32))
        self.texture = mi.Texture2f(self.latents, use_accel=False, filter_mode=dr.FilterMode.Linear,
                                    wrap_mode=dr.WrapMode.Repeat)
        self.table = None
        self._rebuild_table()
        flags = (mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
                 | mi.BSDFFlags.SpatiallyVarying | mi.BSDFFlags.Anisotropic
                 | mi.BSDFFlags.NonSymmetric)
        self.m_components = [flags]
        self.m_flags = flags

    # ----------------------------------------------------------------- set-up
    def _load_decoder(self, props):
        if ("material" in props):
            from ..package_io import load_material_package

            package = load_material_package(props.get("material"))
            basis = None if package.decoder_kind != "basis" else (package.basis_size,
                                                                  package.basis_layers)
            encoding = (package.direction_encoding, package.direction_frequencies)
            for k, v in _layer_properties(package.layers, package.preprocessing,
                                          basis, encoding).items():
                props[k] = v
            if "latents" not in props:
                props["latents"] = mi.TensorXf(package.latents)
        if ("model" in props):
            from ..model.codec import UniversalCodec

            codec = UniversalCodec.load(props.get("model"))
            for k, v in decoder_properties(codec).items():
                props[k] = v
        if "decoder_layers" not in props:
            raise ValueError("unibtf BSDF: give 'model' (a codec path) or the decoder tensors "
                             "of unibtf.render.mitsuba_bsdf.decoder_properties(codec)")
        n = int(props.get("decoder_layers"))
        layers = [np.array(props.get(f"decoder_layer_{i}"), dtype=np.float32) for i in range(n)]
        weights = [np.ascontiguousarray(wb[:-1].T) for wb in layers]  # [out, in]
        biases = [np.ascontiguousarray(wb[-1]) for wb in layers]  # [out]
        self.eps = float(props.get("pre_eps"))
        self.mu = float(props.get("pre_mu"))
        self.sigma = float(props.get("pre_sigma"))
        n_net = int(props.get("decoder_basis_layers", 0))
        self.basis_size = int(props.get("decoder_basis_size", 0)) if n_net else 0
        self.coefficients = None
        self.encoding = self._direction_encoding(props, basis=bool(n_net))
        if not n_net:
            self.net = _drjit_mlp(weights, biases)
            self.latent_size = int(weights[0].shape[1]) - 4
            if int(weights[-1].shape[0]) != 3:
                raise ValueError(f"unibtf BSDF: the decoder must output 3 channels, got "
                                 f"{weights[-1].shape[0]}")
            return
        m = self.basis_size
        from ..model.decoder import direction_feature_count

        inputs = direction_feature_count(*self.encoding)
        if not 0 < n_net <= n or int(weights[0].shape[1]) != inputs \
                or int(weights[n_net - 1].shape[0]) != 3 * (m + 1):
            raise ValueError(f"unibtf BSDF: the basis MLP (decoder_basis_layers {n_net} of "
                             f"{n}) must take {inputs} inputs (direction encoding "
                             f"{self.encoding[0]!r}) to 3 (M + 1) outputs, M = {m}")
        self.net = _drjit_mlp(weights[:n_net], biases[:n_net])
        if n_net < n:
            if int(weights[-1].shape[0]) != m:
                raise ValueError(f"unibtf BSDF: the coefficient MLP must output M = {m}, got "
                                 f"{weights[-1].shape[0]}")
            self.coefficients = _drjit_mlp(weights[n_net:], biases[n_net:])
            self.latent_size = int(weights[n_net].shape[1])
        else:
            self.latent_size = m  # c = z

    @staticmethod
    def _direction_encoding(props, basis: bool) -> tuple[str, int]:
        """(encoding, L) of the properties ``decoder_direction_encoding`` and
        ``decoder_direction_frequencies`` (absent: stereographic); only the basis decoder
        takes another encoding than the stereographic one."""
        from ..model.decoder import (
            DIRECTION_ENCODINGS,
            MAX_DIRECTION_FREQUENCIES,
            is_direction_frequency_count,
        )

        enc = str(props.get("decoder_direction_encoding", "stereographic"))
        if enc not in DIRECTION_ENCODINGS:
            raise ValueError(f"unibtf BSDF: decoder_direction_encoding must be one of "
                             f"{sorted(DIRECTION_ENCODINGS)}, got {enc!r:.40}")
        if enc == "stereographic":
            return enc, 0
        if not basis:
            raise ValueError(f"unibtf BSDF: the concatenating decoder takes only the "
                             f"'stereographic' direction encoding, not {enc!r}")
        freq = props.get("decoder_direction_frequencies", None)
        if not is_direction_frequency_count(freq):
            raise ValueError(f"unibtf BSDF: decoder_direction_frequencies must be an integer "
                             f"in [0, {MAX_DIRECTION_FREQUENCIES}] for the {enc!r} encoding, "
                             f"got {freq!r:.40}")
        return enc, int(freq)

    def _rebuild_table(self):
        if self.table_weight <= 0:
            self.table = None
            return
        lat = np.array(self.latents, copy=False).reshape(-1, self.latent_size)
        mean = lat.mean(axis=0)  # (k,) the material's mean latent
        view, light = table_directions(self.table_views, self.table_lights)
        nv, nl = self.table_views ** 2, self.table_lights ** 2
        views = np.repeat(view.reshape(nv, 3), nl, axis=0)  # (nv * nl, 3), light fastest
        lights = np.tile(light.reshape(nl, 3), (nv, 1))
        z = [mi.Float(np.full(nv * nl, c, dtype=np.float32)) for c in mean]
        v3 = mi.Vector3f(*[mi.Float(views[:, i].astype(np.float32)) for i in range(3)])
        l3 = mi.Vector3f(*[mi.Float(lights[:, i].astype(np.float32)) for i in range(3)])
        rgb = self._decode_latent(z, v3, l3)
        if not self.includes_cosine:
            rgb = rgb * dr.maximum(l3.z, 0.0)
        lum = np.array(mi.luminance(rgb), dtype=np.float64)
        self.table = LightTable(lum.reshape(self.table_views, self.table_views,
                                            self.table_lights, self.table_lights))

    # --------------------------------------------------------------- decoding
    def texture_uv(self, si) -> mi.Point2f:
        """The latent texture's coordinates for a hit (tiling, v convention, Dr.Jit rows)."""
        v = (1.0 - si.uv.y) if self.flip_v else si.uv.y  # unibtf v: up the image
        return mi.Point2f(self.tiling_u * si.uv.x, 1.0 - self.tiling_v * v)

    def _decode_latent(self, z, view, light) -> mi.Color3f:
        """Latent channels (k Floats) + local view/light -> linear RGB (clamped at 0)."""
        ls = mi.Vector2f(light.x, light.y) / (1.0 + light.z)
        vs = mi.Vector2f(view.x, view.y) / (1.0 + view.z)
        if self.basis_size:
            feats = direction_features(ls, vs, *self.encoding)  # [F]
            h = list(self.net(nn.CoopVec(*feats)))  # [3 (M + 1)]
            c = list(z) if self.coefficients is None else \
                list(self.coefficients(nn.CoopVec(*z)))
            y = [h[ch] + (1.0 / float(np.sqrt(self.basis_size))) * sum(
                c[j] * h[3 * (j + 1) + ch] for j in range(self.basis_size)) for ch in range(3)]
            rgb = mi.Color3f(y[0], y[1], y[2])
        else:
            out = list(self.net(nn.CoopVec(*z, ls.x, ls.y, vs.x, vs.y)))
            rgb = mi.Color3f(out[0], out[1], out[2])
        rgb = dr.exp(rgb * self.sigma + self.mu) - self.eps
        return dr.maximum(rgb, 0.0)

    def _view_light(self, ctx, si, wo):
        if ctx.mode == mi.TransportMode.Radiance:
            return si.wi, wo
        return wo, si.wi

    def _value(self, ctx, si, wo, active) -> mi.Color3f:
        view, light = self._view_light(ctx, si, wo)
        active = active & (view.z > 0) & (light.z > 0)
        z = self.texture.eval(self.texture_uv(si), active)
        rgb = self._decode_latent(z, view, light)
        if not self.includes_cosine:
            rgb = rgb * light.z
        return dr.select(active, rgb, 0.0)

    def _pdf(self, ctx, si, wo, active):
        if ctx.mode == mi.TransportMode.Radiance:
            return mixture_pdf(self.table, self.table_weight, si.wi, wo, active)
        return mixture_pdf(None, 0.0, si.wi, wo, active)

    # ------------------------------------------------------- Mitsuba BSDF API
    def eval(self, ctx, si, wo, active=True):
        """Mitsuba's ``BSDF.eval``: the value for the outgoing direction ``wo``."""
        return self._value(ctx, si, wo, active)

    def pdf(self, ctx, si, wo, active=True):
        """Mitsuba's ``BSDF.pdf``: the density with which `sample` picks ``wo``."""
        return self._pdf(ctx, si, wo, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        """Mitsuba's ``BSDF.eval_pdf``: `eval` and `pdf` at ``wo`` together."""
        return self._value(ctx, si, wo, active), self._pdf(ctx, si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        """Mitsuba's ``BSDF.sample``: a sampled outgoing direction and its weight."""
        active = active & (si.wi.z > 0)
        radiance = ctx.mode == mi.TransportMode.Radiance
        table = self.table if radiance else None
        wo = mixture_sample(table, self.table_weight if radiance else 0.0, si.wi,
                            sample1, sample2, active)
        bs = mi.BSDFSample3f()
        bs.wo = wo
        bs.eta = 1.0
        bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
        bs.sampled_component = mi.UInt32(0)
        value, pdf = self.eval_pdf(ctx, si, wo, active)
        bs.pdf = pdf
        ok = active & (pdf > 0)
        weight = dr.select(ok, value / dr.select(ok, pdf, 1.0), 0.0)
        return bs, weight

    def traverse(self, callback):
        """Expose ``latents`` to Mitsuba's parameter tree (not differentiable)."""
        callback.put("latents", self.latents, mi.ParamFlags.NonDifferentiable)

    def parameters_changed(self, keys):
        """Check the latents after Mitsuba changed them."""
        if not keys or "latents" in keys:
            if self.latents.ndim != 3 or self.latents.shape[2] != self.latent_size:
                raise ValueError(f"unibtf BSDF: latents must be (H, W, {self.latent_size}), "
                                 f"got {tuple(self.latents.shape)}")
            self.texture.set_tensor(self.latents)
            self._rebuild_table()

    def to_string(self):
        """A one-line description for Mitsuba's printing."""
        h, w, k = self.latents.shape
        return (f"NeuralBtfBSDF[latents={h}x{w}x{k}, tiling=({self.tiling_u}, {self.tiling_v}), "
                f"includes_cosine={self.includes_cosine}, table_weight={self.table_weight}]")


def _half_difference(ls: mi.Vector2f, vs: mi.Vector2f) -> list:
    """s(h), s(d) (4 Floats) of the half and difference vectors: Dr.Jit's
    `unibtf.model.decoder._half_difference`, with its guards. Every division is one of
    Floats, as torch's: a vector divided by a Float multiplies by its reciprocal (one more
    rounding), which the cancellation in l + v near the pole amplifies (measured: 1e-5 in
    a feature at sin theta_h = 0.17, against 1e-6 with these)."""
    def unit(s):  # inverse stereographic
        r2 = s.x * s.x + s.y * s.y
        q = 1.0 + r2
        return mi.Vector3f(2.0 * s.x / q, 2.0 * s.y / q, (1.0 - r2) / q)

    lt = unit(ls)
    h = lt + unit(vs)
    norm = dr.maximum(dr.sqrt(h.x * h.x + h.y * h.y + h.z * h.z), 1e-12)
    h = mi.Vector3f(h.x / norm, h.y / norm, h.z / norm)
    r = dr.sqrt(h.x * h.x + h.y * h.y)  # sin theta_h
    safe = r > 1e-9
    cos_p = dr.select(safe, h.x / dr.maximum(r, 1e-9), 1.0)
    sin_p = dr.select(safe, h.y / dr.maximum(r, 1e-9), 0.0)
    px, py = cos_p * lt.x + sin_p * lt.y, cos_p * lt.y - sin_p * lt.x  # rotated by -phi_h
    dx, dy, dz = h.z * px - r * lt.z, py, r * px + h.z * lt.z  # then by -theta_h
    dd = dr.maximum(1.0 + dz, 1e-6)
    return [h.x / (1.0 + h.z), h.y / (1.0 + h.z), dx / dd, dy / dd]


def direction_features(ls: mi.Vector2f, vs: mi.Vector2f, encoding: str,
                       frequencies: int) -> list:
    """Stereographic light and view -> the decoder's F direction inputs (Floats), in
    Dr.Jit: `unibtf.model.decoder.direction_features` (docs/method.md "Direction
    features"): the coordinates x, then per frequency j < L sin(2^j pi x), cos(2^j pi x)."""
    x = [ls.x, ls.y, vs.x, vs.y]
    if encoding == "stereographic":
        return x
    if encoding == "half":
        x += _half_difference(ls, vs)
    feats = list(x)
    for j in range(int(frequencies)):
        w = float(np.float32(math.pi * 2.0 ** j))
        a = [c * w for c in x]
        feats += [dr.sin(t) for t in a] + [dr.cos(t) for t in a]
    return feats


def _drjit_mlp(weights: list[np.ndarray], biases: list[np.ndarray]):
    """A packed ``drjit.nn`` network of Linear layers ([out, in] weights, [out] biases)
    with a ReLU after all but the last."""
    mods = []
    for i, w in enumerate(weights):
        mods.append(nn.Linear(w.shape[1], w.shape[0]))
        if i < len(weights) - 1:
            mods.append(nn.ReLU())
    net = nn.Sequential(*mods).alloc(mi.TensorXf, weights[0].shape[1])
    for i, (w, b) in enumerate(zip(weights, biases)):
        net[f"layers.{2 * i}.weights"] = mi.TensorXf(w)
        net[f"layers.{2 * i}.bias"] = mi.TensorXf(b)
    return nn.pack(net, layout="inference")


mi.register_bsdf("unibtf", lambda props: NeuralBtfBSDF(props))
