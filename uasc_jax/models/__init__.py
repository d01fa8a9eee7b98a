"""Learned parts: the multimodal intent GRU ensemble, its training and checkpoints."""

__all__ = ["intent", "training", "checkpoint"]
