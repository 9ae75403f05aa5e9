"""Torch-free runtime: bundle loading, face detection and encoding, text, fusion, the Engine.

Imports only numpy, opencv-python-headless, onnxruntime, tokenizers and the standard library.
"""

from ugotme.runtime.errors import FrameDecodeError, ManifestError, ProtocolError, TurnError, UGotMeError
from ugotme.runtime.bundle.manifest import LABELS, Manifest

__all__ = ["FrameDecodeError", "LABELS", "Manifest", "ManifestError", "ProtocolError", "TurnError",
           "UGotMeError"]
