"""After training: a trained target loaded to act, evaluated, or exported (ONNX)."""
