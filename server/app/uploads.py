"""Reading an uploaded photo (multipart: an ``image`` file and a ``meta`` JSON field), validated; shared by the view
uploads and the AR sessions' relocalization photos."""

from __future__ import annotations

from flask import current_app, request

from server.app.errors import ApiError
from server.app.validation import decode_image, parse_meta


def read_upload() -> tuple[bytes, str, int, int, dict]:
    """(bytes, format, width, height, meta) of a multipart upload, validated."""
    limit = current_app.config["MAX_IMAGE_BYTES"]
    if not (request.mimetype or "").startswith("multipart/form-data"):
        raise ApiError(415, "send multipart/form-data with an 'image' file and a 'meta' JSON field")
    file = request.files.get("image")
    if file is None:
        raise ApiError(400, "image: the file field 'image' is missing", code="invalid_image")
    data = file.stream.read(limit + 1)
    if len(data) > limit:
        raise ApiError(413, f"image: larger than the limit of {limit} bytes")
    meta_text = request.form.get("meta")
    if meta_text is None and "meta" in request.files:
        meta_text = request.files["meta"].stream.read(1 << 20).decode("utf-8", "replace")
    meta = parse_meta(meta_text)
    fmt, width, height = decode_image(data, current_app.config["MAX_PIXELS"], posed="world_from_cam" in meta)
    return data, fmt, width, height, meta
