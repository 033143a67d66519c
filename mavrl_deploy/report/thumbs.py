"""Images for the report as inline PNG data URIs: the network's depth input and the decoder's reconstruction."""

from __future__ import annotations

import base64

import numpy as np


def png_data_uri(img_u8: np.ndarray) -> str:
    """A uint8 image (H, W) or (H, W, 3 BGR) as a data:image/png URI."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img_u8))
    if not ok:
        raise ValueError(f"cannot encode an image of shape {img_u8.shape} as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def depth_thumbnail(img_u8: np.ndarray, width_px: int = 160) -> str:
    """The network input (0 = near .. 255 = far or no return) coloured near-bright, resized to width_px."""
    import cv2

    img = np.asarray(img_u8, dtype=np.uint8)
    h, w = img.shape[:2]
    small = cv2.resize(img, (width_px, max(1, round(h * width_px / w))), interpolation=cv2.INTER_AREA)
    return png_data_uri(cv2.applyColorMap(255 - small, cv2.COLORMAP_INFERNO))


def reconstruction_thumbnail(tiled_u8: np.ndarray, tile_width_px: int = 160) -> str:
    """The decoder's tiled reconstructions (k tiles side by side), each tile tile_width_px wide."""
    img = np.asarray(tiled_u8, dtype=np.uint8)
    h, w = img.shape[:2]
    tiles = max(1, round(w / h))
    return depth_thumbnail(img, tile_width_px * tiles)
