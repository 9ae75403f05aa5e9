"""Graph export: PyTorch -> ONNX with the manifest's signatures, int8 recipes, parity gates, the bundle writer."""
