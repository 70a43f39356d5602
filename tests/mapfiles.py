"""map_server files read as ROS map_server reads them, for the 2D tests."""

from __future__ import annotations

import numpy as np


def map_server_load(yaml_path):
    """map.yaml + PGM read as ROS map_server's image_loader does (trinary, negate 0), with a
    PGM parser of its own: header 'P5 width height maxval', then rows from the top."""
    import yaml

    meta = yaml.safe_load(yaml_path.read_text())
    assert set(meta) >= {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"}
    assert meta["occupied_thresh"] == 0.65 and meta["free_thresh"] == 0.196 and meta["negate"] == 0
    data = (yaml_path.parent / meta["image"]).read_bytes()
    fields, pos = [], 0
    while len(fields) < 4:
        while data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos)
            continue
        end = pos
        while not data[end : end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    assert fields[0] == b"P5" and int(fields[3]) == 255
    w, h = int(fields[1]), int(fields[2])
    pixels = np.frombuffer(data[pos + 1 : pos + 1 + w * h], dtype=np.uint8).reshape(h, w)
    p = (255 - pixels.astype(float)) / 255.0
    out = np.full((h, w), -1, dtype=np.int8)
    out[p > meta["occupied_thresh"]] = 100
    out[p < meta["free_thresh"]] = 0
    return out[::-1], (meta["origin"][0], meta["origin"][1], meta["resolution"])
