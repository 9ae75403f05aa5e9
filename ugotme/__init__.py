"""ugotme: real-time affective human-robot interaction (VL2E served torch-free)."""

__version__ = "0.1.0"
