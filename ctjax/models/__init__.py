"""Model definitions: pure functions over parameter pytrees (nn layers, MiniLM + LoRA, VL-Tracer, CE-Adapter)."""
