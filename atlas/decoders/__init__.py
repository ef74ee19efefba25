"""3D decoders; importing this package registers the built-in ones."""

from atlas.decoders.base import DECODERS
from atlas.decoders import encoder_decoder  # noqa: F401  (register the built-ins)
from atlas.decoders.encoder_decoder import EncoderDecoder3d

__all__ = ["DECODERS", "EncoderDecoder3d"]
