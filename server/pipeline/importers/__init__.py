"""Importers: every supported capture format becomes the same :class:`server.pipeline.scene.Scene`."""
from server.pipeline.importers.llff import read_llff

__all__ = ["read_llff"]
