"""UniversalCodec: the whole universal model plus its preprocessing, saved as one unit.

Owns the public encode/decode calls of docs/api.md (numpy or torch in, the same kind out,
linear RGB on the outside, preprocessed values inside), the shared-angular-weights
encode (the angular MLP runs once per distinct direction pair, not per texel), and the
on-disk format: ``NAME.safetensors`` (weights) beside ``NAME.json`` (format, config,
preprocessing, training record). Unknown JSON keys are an error naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..atomic import atomic_output, atomic_write_text
from ..errors import UnibtfError, check_known_keys
from ..latent_io import LATENT_LIMIT
from ..preprocess import LogStandardize, check_values
from ..sampling import stereographic
from .angular import AngularMLP
from .basis_decoder import BasisDecoder
from .decoder import Decoder
from .encoder import EncoderHead, pool_features
from .projection_encoder import project_latents

__all__ = ["CodecConfig", "UniversalCodec", "load_default_codec", "load_default_codecs",
           "load_codec", "read_codec_record", "model_paths",
           "CODEC_FORMAT", "default_weights_dir", "check_latent_tensor", "MAX_PARAMETERS"]

CODEC_FORMAT = "unibtf-codec"
CODEC_VERSION = 1


@dataclass(frozen=True)
class CodecConfig:
    """Architecture of a universal codec (docs/method.md, Model)."""

    latent_size: int = 32
    """k: floats per texel in the latent maps (8, 16, 32, 64, 128, 256 are shipped)."""
    angular_width: int = 800
    """m: pooled features per channel; the angular MLP outputs 3m weights per pair."""
    angular_hidden: int = 128
    """Width of the angular MLP's hidden layers."""
    angular_layers: int = 4
    """Number of hidden layers of the angular MLP."""
    encoder_hidden: int = 128
    """Hidden width of the encoder head (PReLU -> Linear(3m, this) -> ReLU -> Linear(this, k))."""
    decoder_hidden: int = 106
    """Width of the decoder's hidden layers."""
    decoder_layers: int = 4
    """Number of hidden layers of the decoder."""
    decoder_reads_layers: int = 1
    """N: the basis decoder's output layer reads its last N hidden layers, not only the
    last (a material-adapted codec's option, ``unibtf encode --adapt Q --adapt-layers N``;
    docs/method.md, "An output layer that reads more layers"). It is built as a plain
    ReLU MLP of wider layers: the later hidden layers carry the earlier ones to the output
    layer through extra units (an identity block, or a projection and its negation; exact),
    so every consumer that runs a basis decoder of any layer widths runs it
    (`unibtf.model.basis_decoder.hidden_widths`). 1 for the ``mlp`` kind."""
    direction_encoding: str = "stereographic"
    """How light and view enter the decoder (`unibtf.model.decoder.DIRECTION_ENCODINGS`):
    ``"stereographic"`` (s(light), s(view)), ``"fourier"`` (plus sin/cos at L octave
    frequencies) or ``"half"`` (plus the half and difference vectors; docs/method.md,
    "Direction features"). The native kernels, ONNX, GLSL, the viewer and the Mitsuba
    plugin run all three for the basis decoder, only the first for the concatenating one."""
    direction_frequencies: int = 4
    """L: octave frequencies of the ``fourier`` / ``half`` encodings (unused by
    ``stereographic``)."""
    decoder_kind: str = "mlp"
    """How the latent enters the decoder (`DECODER_KINDS`): ``"mlp"`` (concatenated with the
    directions: the paper's and the presets', and the only kind the native kernels take) or
    ``"basis"`` (RGB linear in the latent over a universal angular basis: the shipped
    weights since issue 18; `unibtf.model.basis_decoder`)."""
    basis_size: int = 0
    """M, the basis decoder's basis functions: 0 takes M = k (RGB linear in the latent);
    another M adds a coefficient MLP z -> M (one ReLU layer of ``decoder_hidden``: a
    non-linear code of k floats over M universal functions). Unused by the ``mlp`` kind."""
    encoder_kind: str = "pooling"
    """How measurements become a latent (`ENCODER_KINDS`): ``"pooling"`` (the angular MLP,
    order-invariant pooling and the encoder head: the paper's) or ``"projection"``
    (the ridge least-squares fit of the M basis coefficients to the measurements through
    the basis decoder's own basis at the measured pairs: needs ``decoder_kind="basis"``;
    with ``basis_size`` 0 the coefficients are the latent and the encoder has no weights
    (the shipped weights'), with ``basis_size`` M a coefficient encoder, a ReLU MLP
    M -> ``encoder_hidden`` -> ``encoder_hidden`` -> k, maps them to the latent; see
    `unibtf.model.projection_encoder`)."""

    def __post_init__(self):
        from .decoder import DIRECTION_ENCODINGS

        if self.direction_encoding not in DIRECTION_ENCODINGS:
            raise UnibtfError(f"codec config direction_encoding must be one of "
                              f"{sorted(DIRECTION_ENCODINGS)}, got {self.direction_encoding!r}")
        if self.decoder_kind not in DECODER_KINDS:
            raise UnibtfError(f"codec config decoder_kind must be one of "
                              f"{sorted(DECODER_KINDS)}, got {self.decoder_kind!r:.40}")
        if self.encoder_kind not in ENCODER_KINDS:
            raise UnibtfError(f"codec config encoder_kind must be one of "
                              f"{sorted(ENCODER_KINDS)}, got {self.encoder_kind!r:.40}")
        if self.encoder_kind == "projection" and self.decoder_kind != "basis":
            raise UnibtfError("codec config encoder_kind 'projection' needs decoder_kind "
                              "'basis' (it fits the basis decoder's coefficients)")
        for f in dataclasses.fields(self):
            if f.name in ("direction_encoding", "decoder_kind", "encoder_kind"):
                continue
            v = getattr(self, f.name)
            lo, hi = _CONFIG_RANGES[f.name]
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= v <= hi:
                raise UnibtfError(f"codec config {f.name} must be an integer in [{lo}, {hi}], "
                                  f"got {v!r}")
            object.__setattr__(self, f.name, int(v))  # numpy integers -> int (JSON, hashing)
        if self.decoder_reads_layers != 1 and (self.decoder_kind != "basis"
                                               or self.decoder_reads_layers > self.decoder_layers):
            raise UnibtfError(f"codec config decoder_reads_layers must be 1, or at most "
                              f"decoder_layers ({self.decoder_layers}) for decoder_kind "
                              f"'basis', got {self.decoder_reads_layers}")
        if self.parameter_count() > MAX_PARAMETERS:
            raise UnibtfError(f"codec config has about {self.parameter_count():,} weights, more "
                              f"than the {MAX_PARAMETERS:,} this unibtf allocates")

    def parameter_count(self) -> int:
        """Weights of the networks the codec allocates (biases aside; a projection codec has
        no angular MLP or encoder head): what allocating them costs."""
        m3 = 3 * self.angular_width
        from .decoder import direction_feature_count

        ah, dh = self.angular_hidden, self.decoder_hidden
        angular = 4 * ah + (self.angular_layers - 1) * ah * ah + ah * m3
        head = m3 + m3 * self.encoder_hidden + self.encoder_hidden * self.latent_size
        if self.encoder_kind != "pooling":  # allocated by the pooling encoder only
            angular = head = 0
        inputs = direction_feature_count(self.direction_encoding, self.direction_frequencies)
        if self.decoder_kind == "basis":
            m = self.basis_size or self.latent_size
            from .basis_decoder import hidden_widths

            widths = [inputs, *hidden_widths(dh, self.decoder_layers, self.decoder_reads_layers, m)]
            decoder = sum(a * b for a, b in zip(widths[:-1], widths[1:])) + \
                widths[-1] * 3 * (m + 1)
            if self.basis_size:
                decoder += self.latent_size * dh + dh * m
                if self.encoder_kind == "projection":  # the coefficient encoder
                    eh = self.encoder_hidden
                    decoder += m * eh + eh * eh + eh * self.latent_size
        else:
            decoder = (self.latent_size + inputs) * dh + (self.decoder_layers - 1) * dh * dh + \
                dh * 3
        return angular + head + decoder

    def to_dict(self) -> dict:
        """The fields; the direction-encoding fields only where the encoding is not the
        stereographic default and ``decoder_kind`` only where it is not ``"mlp"``, so that
        every record written before they existed (saved models, checkpoints, model cards)
        is still exactly this config's."""
        d = dataclasses.asdict(self)
        if d["direction_encoding"] == "stereographic" and d["direction_frequencies"] == 4:
            del d["direction_encoding"], d["direction_frequencies"]
        if d["decoder_kind"] == "mlp":
            del d["decoder_kind"]
        if d["basis_size"] == 0:
            del d["basis_size"]
        if d["encoder_kind"] == "pooling":
            del d["encoder_kind"]
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "<config>") -> "CodecConfig":
        """From `to_dict`'s record; every field is range-checked before anything is
        allocated, and errors name ``source`` (the file)."""
        if not isinstance(d, dict):
            raise UnibtfError(f"{source}: codec config must be an object, got {d!r}")
        check_known_keys(d, {f.name for f in dataclasses.fields(cls)}, source, "codec config keys")
        try:
            return cls(**d)
        except UnibtfError as e:
            raise UnibtfError(f"{source}: {e}") from None


DECODER_KINDS = {
    "mlp": "[z, direction features] -> ReLU MLP -> RGB (the paper's)",
    "basis": "direction features -> ReLU MLP -> M + 1 RGB basis values; RGB linear in c(z)",
}
"""How the latent enters the decoder (``CodecConfig.decoder_kind``): name -> what it is."""

ENCODER_KINDS = {
    "pooling": "angular MLP -> order-invariant pooling -> encoder head (the paper's)",
    "projection": "ridge least squares onto the basis decoder's basis at the measured pairs "
                  "(then a coefficient-encoder MLP M -> k where basis_size is M)",
}
"""How measurements become a latent (``CodecConfig.encoder_kind``): name -> what it is."""

# Inclusive ranges of the config fields. The shipped and paper models sit far inside
# (k 8..128, m 128..800, widths 106..128, 2..4 layers); the bounds only stop a damaged or
# hostile JSON from allocating gigabytes or building a network that cannot run.
_CONFIG_RANGES = {"latent_size": (1, 1024), "angular_width": (1, 8192),
                  "angular_hidden": (1, 4096), "angular_layers": (1, 32),
                  "encoder_hidden": (1, 4096), "decoder_hidden": (1, 4096),
                  "decoder_layers": (1, 32), "decoder_reads_layers": (1, 32),
                  "direction_frequencies": (0, 16),
                  "basis_size": (0, 4096)}
MAX_PARAMETERS = 1 << 26
"""Most weights a codec config may ask for (256 MiB of float32; the paper model has ~0.6 M)."""


def check_latent_tensor(z: torch.Tensor, what: str = "latents") -> None:
    """Refuse NaN, Inf and |z| > `LATENT_LIMIT` in ``z`` [N, k] (see `unibtf.latent_io`).

    One pass on the good path (``aminmax``, no temporary; NaN propagates through it), so
    the decoder's hot path does not notice it (8 M floats: ~8 ms, against seconds of
    decoding); the first bad row is looked up only on failure."""
    if z.numel() == 0:
        return
    lo, hi = torch.aminmax(z)
    if bool(lo >= -LATENT_LIMIT) and bool(hi <= LATENT_LIMIT):
        return
    bad = ~(z.abs() <= LATENT_LIMIT)  # NaN compares False
    row, col = (int(i) for i in bad.reshape(z.shape[0], -1).nonzero()[0])
    value = float(z.reshape(z.shape[0], -1)[row, col])
    raise UnibtfError(f"{what} row {row}, channel {col} is {value:.6g}: latents must be finite "
                      f"with |z| <= {LATENT_LIMIT:g} (the encoder's stay below ~10)")


def _as_tensor(x, device, dtype=torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype)
    x = np.asarray(x)
    if not x.flags.writeable:
        x = x.copy()
    return torch.as_tensor(x, dtype=dtype, device=device)


class UniversalCodec(nn.Module):
    """Angular MLP + encoder head + decoder + `LogStandardize`, shared by all materials."""

    source_path: Path
    """The weights file a loaded codec came from; absent on a codec built in memory."""

    def __init__(self, config: CodecConfig | None = None,
                 preprocessing: LogStandardize | None = None):
        super().__init__()
        self.config = config or CodecConfig()
        c = self.config
        # the pooling encoder's networks; a projection codec has none (nor saves any)
        self.angular: AngularMLP | None = None
        self.head: EncoderHead | None = None
        if c.encoder_kind == "pooling":
            self.angular = AngularMLP(c.angular_width, c.angular_hidden, c.angular_layers)
            self.head = EncoderHead(c.angular_width, c.latent_size, c.encoder_hidden)
        if c.decoder_kind == "basis":
            self.decoder: Decoder | BasisDecoder = BasisDecoder(
                c.latent_size, c.decoder_hidden, c.decoder_layers, c.direction_encoding,
                c.direction_frequencies, c.basis_size, c.decoder_reads_layers)
        else:
            self.decoder = Decoder(c.latent_size, c.decoder_hidden, c.decoder_layers,
                                   c.direction_encoding, c.direction_frequencies)
        # projection onto M != k basis functions: their M coefficients -> the k latents
        self.coefficient_encoder: nn.Sequential | None = None
        if c.encoder_kind == "projection" and c.basis_size:
            eh = c.encoder_hidden
            self.coefficient_encoder = nn.Sequential(
                nn.Linear(c.basis_size, eh), nn.ReLU(), nn.Linear(eh, eh), nn.ReLU(),
                nn.Linear(eh, c.latent_size))
        self.preprocessing = preprocessing or LogStandardize()
        self.training_record: dict = {}
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """He-normal weights (std sqrt(2 / fan_in)) before every ReLU/PReLU, std
        sqrt(1 / fan_in) on the three output layers, zero biases.

        PyTorch's default Linear init shrinks the signal by about sqrt(3) per layer; over
        the angular MLP, the pooling and the encoder head the latents start near zero
        (std ~0.005), the decoder ignores them and plain SGD (the ``paper`` recipe) does
        not get off the ground. This init keeps activations at unit scale."""
        # a pooling codec draws the same weights as before projection codecs dropped the
        # angular MLP; a projection codec draws fewer (its decoder's start differs per seed)
        seqs: list[nn.Sequential] = [self.decoder.net]
        if self.angular is not None:
            seqs.insert(0, self.angular.net)
        coefficients = getattr(self.decoder, "coefficients", None)
        if isinstance(coefficients, nn.Sequential):  # the basis decoder's z -> M MLP
            seqs.append(coefficients)
        if self.coefficient_encoder is not None:  # the projection's M -> k MLP
            seqs.append(self.coefficient_encoder)
        for seq in seqs:
            linears = [m for m in seq if isinstance(m, nn.Linear)]
            for i, layer in enumerate(linears):
                gain = 2.0 if i < len(linears) - 1 else 1.0
                nn.init.normal_(layer.weight, 0.0, (gain / layer.in_features) ** 0.5)
                nn.init.zeros_(layer.bias)
        if self.head is None:
            return
        for layer, gain in ((self.head.fc1, 2.0), (self.head.fc2, 1.0)):
            nn.init.normal_(layer.weight, 0.0, (gain / layer.in_features) ** 0.5)
            nn.init.zeros_(layer.bias)

    # ------------------------------------------------------------------ basics
    @property
    def latent_size(self) -> int:
        """k, the latent size."""
        return self.config.latent_size

    @property
    def device(self) -> torch.device:
        """The device of the parameters."""
        return next(self.parameters()).device

    def preprocess(self, values):
        """Linear RGB -> the model's value space (docs/conventions.md, Preprocessing)."""
        return self.preprocessing.forward(values)

    def postprocess(self, y):
        """The model's value space -> linear RGB."""
        return self.preprocessing.inverse(y)

    # ------------------------------------------------- tensor-level (training)
    def angular_weights(self, inputs: torch.Tensor) -> torch.Tensor:
        """[n, 4] stereographic (s(light), s(view)) -> what the encoder needs of the n
        pairs: the angular weights [n, 3, m] (pooling), or the basis decoder's basis at
        the pairs [n, M + 1, 3] (projection). Callers pass it on to `encode_preprocessed`
        / `encode_linear` unopened."""
        if isinstance(self.decoder, BasisDecoder) and self.config.encoder_kind == "projection":
            return self.decoder.basis(inputs[:, :2], inputs[:, 2:])
        return self.pooling_networks()[0](inputs)

    def pooling_networks(self) -> tuple[AngularMLP, EncoderHead]:
        """The pooling encoder's angular MLP and head (a projection codec has none)."""
        if self.angular is None or self.head is None:
            raise UnibtfError("this codec's encoder is the projection encoder: it has no "
                              "angular MLP or encoder head (CodecConfig.encoder_kind)")
        return self.angular, self.head

    def encode_preprocessed(self, y: torch.Tensor, weights: torch.Tensor,
                            mask: torch.Tensor | None = None) -> torch.Tensor:
        """y [B, n, 3] preprocessed, weights (`angular_weights` of the n pairs), mask [B, n]
        -> latents [B, k]."""
        if self.config.encoder_kind == "projection":
            return self.latents_of_coefficients(project_latents(y, weights, mask))
        return self.pooling_networks()[1](pool_features(y, weights, mask))

    def latents_of_coefficients(self, coefficients: torch.Tensor) -> torch.Tensor:
        """The projection encoder's basis coefficients [B, M] -> latents [B, k]: the
        coefficient encoder where the decoder has M != k functions, else themselves."""
        if self.coefficient_encoder is None:
            return coefficients
        return self.coefficient_encoder(coefficients)

    def encode_linear(self, values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Linear-RGB values [B, n, 3] (a tensor this call may overwrite) -> latents [B, k].

        The pooling is linear in ``y = (log(x + eps) - mu) / sigma``, so the log is taken
        and centred in place (centred values keep the float32 pooling sum accurate) and
        1 / sigma is applied to the small [B, 3, m] features instead of every value:
        ``mean(y A) = mean((log(x + eps) - mu) A) / sigma``.
        """
        pre = self.preprocessing
        if self.config.encoder_kind == "projection":
            y = values.add_(pre.eps).log_().sub_(pre.mu).div_(pre.sigma)
            return self.latents_of_coefficients(project_latents(y, weights))
        centred = values.add_(pre.eps).log_().sub_(pre.mu)  # [B, n, 3]
        return self.pooling_networks()[1](pool_features(centred, weights) / pre.sigma)

    def decode_preprocessed(self, latents: torch.Tensor, light_s: torch.Tensor,
                            view_s: torch.Tensor) -> torch.Tensor:
        """latents [N, k], light_s/view_s [N, 2] -> preprocessed RGB [N, 3]."""
        return self.decoder(latents, light_s, view_s)

    @staticmethod
    def direction_inputs(light, view, device=None) -> torch.Tensor:
        """(n, 3) light and view unit vectors -> [n, 4] stereographic inputs."""
        light = _as_tensor(light, device)
        view = _as_tensor(view, device)
        return torch.cat([stereographic(light), stereographic(view)], dim=-1)

    # -------------------------------------------------- public (docs/api.md)
    @torch.inference_mode()
    def encode(self, values, light, view, chunk_texels: int = 1024,
               clamp_negative: bool = True):
        """Texel measurements -> latent vectors.

        values: (N, n, 3) linear RGB; light, view: (n, 3) unit vectors (the pairs of the
        n samples, any order, any count). Returns (N, k), numpy or torch as ``values``.
        The angular weights are computed once for the n pairs and shared by all texels.
        """
        is_np = not isinstance(values, torch.Tensor)
        v = _as_tensor(values, self.device)
        if v.ndim != 3 or v.shape[2] != 3:
            raise UnibtfError(f"values must have shape (N, n, 3), got {tuple(v.shape)}")
        if tuple(np.shape(light)) != (v.shape[1], 3) or tuple(np.shape(view)) != (v.shape[1], 3):
            raise UnibtfError(
                f"light and view must have shape ({v.shape[1]}, 3) to match values "
                f"{tuple(v.shape)}, got {tuple(np.shape(light))} and {tuple(np.shape(view))}")
        v = check_values(v, "values", clamp_negative=clamp_negative)
        weights = self.angular_weights(self.direction_inputs(light, view, self.device))
        out = torch.empty((v.shape[0], self.latent_size), dtype=torch.float32, device=self.device)
        for s in range(0, v.shape[0], chunk_texels):
            chunk = v[s:s + chunk_texels].clone()  # encode_linear works in place
            out[s:s + chunk_texels] = self.encode_linear(chunk, weights)
        return out.cpu().numpy() if is_np else out

    @torch.inference_mode()
    def decode(self, latents, light, view, chunk: int = 65536):
        """Latents + directions -> linear RGB.

        latents: (N, k); light, view: (N, 3) unit vectors (one pair per latent). Returns
        (N, 3), numpy or torch as ``latents``.
        """
        is_np = not isinstance(latents, torch.Tensor)
        z = _as_tensor(latents, self.device)
        if z.ndim != 2 or z.shape[1] != self.latent_size:
            raise UnibtfError(
                f"latents must have shape (N, {self.latent_size}), got {tuple(z.shape)}"
            )
        check_latent_tensor(z)
        lt = _as_tensor(light, self.device)
        vw = _as_tensor(view, self.device)
        if lt.shape != (z.shape[0], 3) or vw.shape != (z.shape[0], 3):
            raise UnibtfError(f"light and view must have shape ({z.shape[0]}, 3), got "
                              f"{tuple(lt.shape)} and {tuple(vw.shape)}")
        ls, vs = stereographic(lt), stereographic(vw)
        out = torch.empty((z.shape[0], 3), dtype=torch.float32, device=self.device)
        for s in range(0, z.shape[0], chunk):
            e = s + chunk
            out[s:e] = self.postprocess(self.decode_preprocessed(z[s:e], ls[s:e], vs[s:e]))
        return out.cpu().numpy() if is_np else out

    # ------------------------------------------------------------ save / load
    def save(self, path: str | os.PathLike, extra: dict | None = None) -> Path:
        """Write ``path`` (.safetensors) and its ``.json`` beside it; atomic. Returns the .json."""
        from safetensors.torch import save_file

        weights_path, json_path = model_paths(path)
        record = {
            "format": CODEC_FORMAT,
            "version": CODEC_VERSION,
            "config": self.config.to_dict(),
            "preprocessing": self.preprocessing.to_dict(),
            "training": {**self.training_record, **(extra or {})},
        }
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        with atomic_output(weights_path) as tmp:
            save_file(state, str(tmp))
        atomic_write_text(json_path, json.dumps(record, indent=2, default=str) + "\n")
        return json_path

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> "UniversalCodec":
        """Load a codec from its .safetensors, its .json, or a folder holding model.*."""
        from safetensors.torch import load_file

        weights_path, json_path = model_paths(path)
        for p in (weights_path, json_path):
            if not p.is_file():
                raise UnibtfError(
                    f"{p}: no such model file (a codec is NAME.safetensors + NAME.json)"
                )
        record = read_codec_record(json_path)
        config = CodecConfig.from_dict(record["config"], source=str(json_path))
        pre = LogStandardize.from_dict(record["preprocessing"], source=str(json_path))
        codec = cls(config, pre)
        try:
            state = load_file(str(weights_path))
        except Exception as e:  # safetensors raises its own error types
            raise UnibtfError(f"{weights_path}: cannot read weights ({e})") from None
        if config.encoder_kind != "pooling":  # files saved before projection codecs had none
            state = {k: v for k, v in state.items()
                     if not k.startswith(("angular.", "head."))}
        missing = set(codec.state_dict()) - set(state)
        extra = set(state) - set(codec.state_dict())
        if missing or extra:
            raise UnibtfError(f"{weights_path}: weights do not match the config "
                              f"(missing {sorted(missing)[:3]}, unexpected {sorted(extra)[:3]})")
        try:
            codec.load_state_dict(state)
        except RuntimeError as e:
            raise UnibtfError(f"{weights_path}: weights do not match the config: {e}") from None
        codec.training_record = record.get("training", {})
        codec.source_path = weights_path
        return codec.to(device).eval()


def read_codec_record(path: str | os.PathLike) -> dict:
    """The checked JSON record of a saved codec (``path``: its .safetensors, its .json or a
    folder holding model.*): format, version and known keys, or an error naming the file."""
    json_path = model_paths(path)[1]
    if not json_path.is_file():
        raise UnibtfError(f"{json_path}: no model record (a codec is NAME.safetensors + NAME.json)")
    try:
        record = json.loads(json_path.read_text())
    except json.JSONDecodeError as e:
        raise UnibtfError(f"{json_path}: not valid JSON ({e})") from None
    if not isinstance(record, dict):
        raise UnibtfError(f"{json_path}: not a {CODEC_FORMAT} record (a JSON object)")
    check_known_keys(record, {"format", "version", "config", "preprocessing", "training"},
                     json_path, "keys")
    if record.get("format") != CODEC_FORMAT or record.get("version") != CODEC_VERSION:
        raise UnibtfError(f"{json_path}: not a {CODEC_FORMAT} v{CODEC_VERSION} record")
    for key in ("config", "preprocessing"):
        if not isinstance(record.get(key), dict):
            raise UnibtfError(f"{json_path}: the record's {key!r} must be an object, got "
                              f"{record.get(key)!r}")
    if not isinstance(record.get("training", {}), dict):
        raise UnibtfError(f"{json_path}: the record's 'training' must be an object")
    return record


def model_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """(NAME.safetensors, NAME.json) of a saved codec given either file or a folder
    (``model.*`` inside). Only those two suffixes are replaced: ``a.model.safetensors``
    pairs with ``a.model.json``."""
    p = Path(path)
    if p.is_dir():
        p = p / "model.safetensors"
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def default_weights_dir() -> Path:
    """Folder of the weights shipped inside the package."""
    return Path(__file__).resolve().parent.parent / "weights"


def load_default_codec(latent_size: int = 32, device: str | torch.device = "cpu") -> UniversalCodec:
    """The shipped universal model (``cpu`` configuration, trained on the procedural
    database; see ``weights/MODEL_CARD.md``)."""
    path = default_weights_dir() / f"cpu_k{latent_size}.safetensors"
    if not path.is_file():
        have = sorted(p.stem for p in default_weights_dir().glob("*.safetensors"))
        raise UnibtfError(f"no shipped weights for latent size {latent_size} at {path}; "
                          f"shipped: {have or 'none'}")
    return UniversalCodec.load(path, device=device)


def load_default_codecs(latent_sizes, log=None) -> list[UniversalCodec]:
    """The shipped codecs of ``latent_sizes`` that are present, in order; each missing one
    is reported through ``log`` (a callable taking a line) and skipped."""
    codecs = []
    for k in latent_sizes:
        try:
            codecs.append(load_default_codec(int(k)))
        except UnibtfError as e:
            if log is not None:
                log(f"note: skipping k = {k}: {e}")
    return codecs


def load_codec(model=None, latent_size: int = 32,
               device: str | torch.device = "cpu") -> UniversalCodec:
    """A codec from ``model`` (a .safetensors/.json path or a folder), or the shipped one of
    ``latent_size`` when ``model`` is None or ``"default"``."""
    if model is None or str(model) == "default":
        return load_default_codec(latent_size, device=device)
    return UniversalCodec.load(model, device=device)
