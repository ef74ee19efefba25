"""3D decoders; importing this package registers the built-in ones."""

from .base import DECODERS
from . import encoder_decoder  # noqa: F401  (register the built-ins)
from .encoder_decoder import EncoderDecoder3d

__all__ = ["DECODERS", "EncoderDecoder3d"]
