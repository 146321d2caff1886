"""`larpose export`: a trained run -> an ONNX model bundle (graphs, manifest, samples)."""
