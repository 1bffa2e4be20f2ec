"""Checks on what a phone sends: pose and intrinsics metadata, and uploaded images (validated by decoding)."""

from __future__ import annotations

import io
import json
import math

import numpy as np

from server.app.errors import ApiError

ROTATION_TOL = 1e-3
IMAGE_FORMATS = {"JPEG": ("jpg", "image/jpeg"), "PNG": ("png", "image/png")}


def bad(field: str, message: str) -> ApiError:
    return ApiError(400, f"{field}: {message}", code="invalid_" + field.split(".")[0].split("[")[0])


def finite_numbers(value, count: int, field: str) -> list[float]:
    if not isinstance(value, list) or len(value) != count:
        raise bad(field, f"must be a list of {count} numbers")
    out = []
    for x in value:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise bad(field, f"must be {count} finite numbers")
        out.append(float(x))
    return out


def rigid_column_major(value, field: str = "world_from_cam") -> list[float]:
    """16 finite numbers, column-major, forming a rigid transform (rotation orthonormal to 1e-3, last row 0 0 0 1)."""
    m16 = finite_numbers(value, 16, field)
    M = np.asarray(m16, dtype=np.float64).reshape(4, 4).T
    if np.abs(M[3] - [0, 0, 0, 1]).max() > ROTATION_TOL:
        raise bad(field, "is not a rigid transform (its last row must be 0 0 0 1; send it column-major)")
    R = M[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise bad(field, f"rotation is not orthonormal (|R R^T - I| = {err:.2g}); send a rigid transform")
    if np.abs(M[:3, 3]).max() > 1e6:
        raise bad(field, "translation is implausibly large")
    return m16


def positive_int(value, field: str, limit: int = 1 << 16) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value != int(value)
        or not 0 < value <= limit
    ):
        raise bad(field, f"must be a positive whole number (at most {limit})")
    return int(value)


def intrinsics_K(value, field: str = "K") -> list[list[float]]:
    if not isinstance(value, list) or len(value) != 3 or not all(isinstance(r, list) for r in value):
        raise bad(field, "must be a 3x3 matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]")
    rows = [finite_numbers(r, 3, f"{field}[{i}]") for i, r in enumerate(value)]
    K = np.asarray(rows)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] or K[2, 0] or K[2, 1] or K[2, 2] != 1:
        raise bad(field, "must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    return rows


def projection(value, field: str = "projection") -> list[float]:
    p = finite_numbers(value, 16, field)
    if p[0] <= 0 or p[5] <= 0:
        raise bad(field, "must be a perspective projection (P[0] and P[5] > 0, column-major)")
    return p


def ar_session_id(value, field: str = "ar_session") -> str:
    """The id the phone gave its AR (WebXR) session: a short printable string."""
    if not isinstance(value, str) or not 0 < len(value) <= 64 or not value.isprintable():
        raise bad(field, "must be a printable string of 1 to 64 characters")
    return value


MAX_FOCAL_FACTOR = 100.0  # focal lengths beyond 1/100..100 x the image size are no lens: a broken matrix


def check_intrinsics(fx: float, fy: float, cx: float, cy: float, width: int, height: int, field: str) -> None:
    """What the pipeline needs from a camera: finite, positive focal lengths and the principal point inside."""
    values = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
    for name, value in values.items():
        if not math.isfinite(value):
            raise bad(field, f"gives {name} = {value} pixels for a {width}x{height} image; it must be finite")
    size = max(width, height)
    for name in ("fx", "fy"):
        if not size / MAX_FOCAL_FACTOR <= values[name] <= MAX_FOCAL_FACTOR * size:
            raise bad(
                field,
                f"gives the focal length {name} = {values[name]:.4g} pixels for a {width}x{height} "
                f"image; it must be positive, from 1/{MAX_FOCAL_FACTOR:g} to {MAX_FOCAL_FACTOR:g} x "
                "the image size",
            )
    if not 0 <= cx <= width or not 0 <= cy <= height:
        raise bad(field, f"puts the principal point at ({cx:.4g}, {cy:.4g}), outside the {width}x{height} image")


def projection_intrinsics(p: list[float], width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from a column-major WebXR projection for a width x height image (DESIGN.md)."""
    with np.errstate(over="ignore", invalid="ignore"):
        fx, fy = np.float64(p[0]) * width / 2, np.float64(p[5]) * height / 2
        cx, cy = (1 - np.float64(p[8])) * width / 2, (1 + np.float64(p[9])) * height / 2
    return float(fx), float(fy), float(cx), float(cy)


def parse_meta(text: str | None, require_pose: bool = False) -> dict:
    """The ``meta`` form field of an upload, validated; field names in errors match the API."""
    if text is None:
        raise ApiError(400, "meta: the form field 'meta' (JSON) is missing", code="invalid_meta")
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        raise ApiError(400, "meta: is not valid JSON", code="invalid_meta") from None
    if not isinstance(doc, dict):
        raise ApiError(400, "meta: must be a JSON object", code="invalid_meta")
    meta: dict = {}
    meta["width"] = positive_int(doc.get("width"), "width")
    meta["height"] = positive_int(doc.get("height"), "height")
    if doc.get("world_from_cam") is not None:
        meta["world_from_cam"] = rigid_column_major(doc["world_from_cam"])
    elif require_pose:
        raise bad("world_from_cam", "is required (16 numbers, column-major)")
    if doc.get("projection") is not None:
        meta["projection"] = projection(doc["projection"])
        check_intrinsics(
            *projection_intrinsics(meta["projection"], meta["width"], meta["height"]),
            meta["width"],
            meta["height"],
            "projection",
        )
    if doc.get("K") is not None:
        meta["K"] = intrinsics_K(doc["K"])
        K = meta["K"]
        check_intrinsics(K[0][0], K[1][1], K[0][2], K[1][2], meta["width"], meta["height"], "K")
    if "world_from_cam" in meta and "projection" not in meta and "K" not in meta:
        raise bad("projection", "a posed view needs 'projection' (16 numbers) or 'K' (3x3)")
    ts = doc.get("timestamp")
    if ts is not None:
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts):
            raise bad("timestamp", "must be a finite number")
        meta["timestamp"] = float(ts)
    if doc.get("ar_session") is not None:
        meta["ar_session"] = ar_session_id(doc["ar_session"])
    key = doc.get("idempotency_key")
    if key is not None:
        if not isinstance(key, str) or not 0 < len(key) <= 128 or not key.isprintable():
            raise bad("idempotency_key", "must be a printable string of 1 to 128 characters")
        meta["idempotency_key"] = key
    return meta


ROTATING_ORIENTATIONS = {5, 6, 7, 8}  # EXIF orientations that swap width and height


def exif_orientation(im) -> int:
    try:
        value = int(im.getexif().get(0x0112, 1))
    except Exception:  # a malformed EXIF block: the decoders treat it as absent
        return 1
    return value if 1 <= value <= 8 else 1


def decode_image(data: bytes, max_pixels: int, posed: bool = False) -> tuple[str, int, int]:
    """(format, width, height) of a JPEG or PNG, fully decoded; anything else is a 400 naming the field.

    The size is the one the pipeline sees: its decoder (OpenCV) applies the EXIF orientation, so a rotating
    orientation swaps width and height here too. A posed view (``posed``) must carry upright pixels: its
    projection describes the pixels as sent, which a rotation would no longer match.
    """
    from PIL import Image

    if not data:
        raise bad("image", "is empty")
    try:
        with Image.open(io.BytesIO(data)) as im:
            fmt = im.format
            width, height = im.size
            if fmt not in IMAGE_FORMATS:
                raise bad("image", f"must be JPEG or PNG, got {fmt}")
            if width * height > max_pixels:
                raise bad("image", f"has {width}x{height} pixels, more than the limit of {max_pixels}")
            im.load()  # a truncated or corrupt file fails here
            orientation = exif_orientation(im)
        if orientation != 1 and posed:
            raise bad(
                "image",
                f"has EXIF orientation {orientation} (the pixels are stored rotated or mirrored); a "
                "view with a pose must be sent upright, as its projection describes it",
            )
        if orientation in ROTATING_ORIENTATIONS:
            width, height = height, width
    except ApiError:
        raise
    except Image.DecompressionBombError:
        raise bad("image", f"has more pixels than the limit of {max_pixels}") from None
    except Exception:  # PIL raises many types for corrupt input
        raise bad("image", "cannot be decoded as a JPEG or PNG image") from None
    return fmt, width, height


def thumbnail_jpeg(data: bytes, size: int = 240) -> bytes:
    from PIL import Image

    from PIL import ImageOps

    with Image.open(io.BytesIO(data)) as im:
        upright = ImageOps.exif_transpose(im).convert("RGB")  # upright, as the pipeline sees it
        upright.thumbnail((size, size))
        out = io.BytesIO()
        upright.save(out, "JPEG", quality=80)
    return out.getvalue()


def json_body(request, require_json: bool = False) -> dict:
    """The request's JSON object ({} for an empty body); malformed or too deeply nested JSON is a 400.

    ``require_json``: only ``Content-Type: application/json`` is accepted (415 otherwise), so a cross-site form
    or ``text/plain`` POST, which a browser sends without asking, cannot reach the route.
    """
    if require_json and request.mimetype != "application/json":
        raise ApiError(
            415,
            "send the body as JSON with 'Content-Type: application/json' (an empty object {} is fine)",
            code="unsupported_media_type",
        )
    try:
        doc = request.get_json(silent=True)
    except RecursionError:
        raise ApiError(400, "the body is nested too deeply to be a request", code="invalid_json") from None
    if doc is None and request.content_length:
        raise ApiError(400, "the body must be a JSON object (Content-Type: application/json)", code="invalid_json")
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ApiError(400, "the body must be a JSON object", code="invalid_json")
    return doc
