"""COLMAP sparse model importer (binary or text, read through ``pycolmap.Reconstruction``)."""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from server.errors import SceneError


def read_points3D_binary(path: str | Path) -> np.ndarray:
    """XYZ (N, 3) of a COLMAP ``points3D.bin``, read from the documented binary layout.

    pycolmap only reads whole models; this reads the points of a model that lacks ``images.bin`` (as the shared
    LLFF captures do) so that they can still give depth bounds."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"{path} cannot be read ({exc.strerror})") from None
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        offset = 8
        xyz = np.empty((count, 3))
        record = struct.Struct("<Q3d3Bd Q".replace(" ", ""))
        for i in range(count):
            _, x, y, z, _, _, _, _, track_length = record.unpack_from(data, offset)
            xyz[i] = (x, y, z)
            offset += record.size + 8 * track_length
    except struct.error:
        raise SceneError(f"{path} is truncated or not a COLMAP points3D.bin") from None
    if offset != len(data):
        raise SceneError(f"{path} is not a COLMAP points3D.bin ({len(data) - offset} bytes left over)")
    return xyz
