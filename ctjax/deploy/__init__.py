"""Deployment: batched inference, export (safetensors, StableHLO, ONNX), the HTTP server and its client."""
