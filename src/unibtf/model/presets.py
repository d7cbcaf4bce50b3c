"""Named model configurations: ``paper`` (docs/method.md, unchanged) and ``cpu``.

Each preset is a `CodecConfig` with a one-line description. Training recipes (batch,
optimiser, epochs, samples per step) live in `unibtf.train.recipes`.
"""

from __future__ import annotations

from dataclasses import replace

from ..errors import UnibtfError
from .codec import CodecConfig

__all__ = ["MODEL_PRESETS", "model_preset"]

MODEL_PRESETS: dict[str, tuple[str, CodecConfig]] = {
    "paper": ("Rainer et al. 2020: m = 800, angular 4 x 128, encoder 128, decoder 4 x 106, k = 32",
              CodecConfig(latent_size=32, angular_width=800, angular_hidden=128,
                          angular_layers=4, encoder_hidden=128, decoder_hidden=106,
                          decoder_layers=4)),
    "cpu": ("2-core CPU: m = 128 (6x fewer pooled features), same encoder head and decoder",
            CodecConfig(latent_size=32, angular_width=128, angular_hidden=128,
                        angular_layers=4, encoder_hidden=128, decoder_hidden=106,
                        decoder_layers=4)),
}


def model_preset(name: str, latent_size: int | None = None) -> CodecConfig:
    """The preset ``name``, optionally with another latent size k."""
    try:
        cfg = MODEL_PRESETS[name][1]
    except KeyError:
        raise UnibtfError(f"unknown model preset {name!r}; choose one of "
                          f"{sorted(MODEL_PRESETS)}") from None
    return cfg if latent_size is None else replace(cfg, latent_size=latent_size)
