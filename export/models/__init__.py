"""PyTorch model definitions (VL2E, InceptionResnetV1, MTCNN) and checkpoint loading."""
