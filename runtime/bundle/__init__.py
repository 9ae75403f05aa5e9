"""Opening a bundle: the manifest contract, onnxruntime sessions, this CPU and the int8 self-check."""
