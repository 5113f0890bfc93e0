"""training: LoFTR fine-tuning on synthetic lunar hillshades, evaluation and ONNX export (needs torch)."""
