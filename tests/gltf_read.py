"""A minimal .glb reader for the tests: the JSON chunk and node transforms, no Blender."""
import json
import struct

import numpy as np

from scan2cad.core.geometry import trs_to_matrix


def read_glb(path) -> dict:
    data = open(path, "rb").read()
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert magic == b"glTF" and version == 2 and length == len(data)
    chunk_length, chunk_type = struct.unpack("<I4s", data[12:20])
    assert chunk_type == b"JSON"
    return json.loads(data[20:20 + chunk_length])


def node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # glTF stores column-major
    x, y, z, w = node.get("rotation", [0, 0, 0, 1])  # glTF quaternions are xyzw
    return trs_to_matrix(node.get("translation", [0, 0, 0]), [w, x, y, z], node.get("scale", [1, 1, 1]))
