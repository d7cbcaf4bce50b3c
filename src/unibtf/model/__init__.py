"""The universal model (docs/method.md): angular MLP, mean pooling, encoder head, decoder.

`UniversalCodec` bundles them with the preprocessing; `presets` names the `paper` and
`cpu` configurations.
"""

from .angular import AngularMLP
from .codec import CodecConfig, UniversalCodec, load_default_codec
from .decoder import Decoder
from .encoder import EncoderHead, pool_features
from .presets import MODEL_PRESETS, model_preset

__all__ = ["AngularMLP", "EncoderHead", "pool_features", "Decoder", "CodecConfig",
           "UniversalCodec", "load_default_codec", "MODEL_PRESETS", "model_preset"]
