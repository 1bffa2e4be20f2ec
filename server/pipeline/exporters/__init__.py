"""Exporters: a :class:`server.pipeline.scene.Scene` written in other tools' formats (COLMAP text, LLFF)."""
