"""Serving room: a trained run's tracker as an MLflow model (``tracker_model``: the pyfunc model's code;
``registry``: log it, register it, load it back) and its ONNX export."""
