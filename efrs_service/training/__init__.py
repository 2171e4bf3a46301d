"""Offline training of the terrain CNN (section II.E). The only package that imports torch.

The service runs the exported ONNX model in onnxruntime and never needs torch; install the
`train` extra to use this package.
"""
