"""Image reading and the input protocols (spec section 2 and 15).

Official MegaDepth protocol (the default): resize so the longest side is `resize`, floor both
sides to multiples of 32, zero-pad bottom-right to a square with a validity mask; keypoints are
mapped back with scale = (w_orig / w_resized, h_orig / h_resized).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import cv2
import numpy as np

from .config import DF


class PreparedImage(NamedTuple):
    """image [S, S, 3] float32 RGB in [0, 1]; mask [S, S] bool; scale (sx, sy) float32; hw_orig."""

    image: np.ndarray
    mask: np.ndarray
    scale: np.ndarray
    hw_orig: tuple[int, int]


def need(path, what: str):
    """`path` if it exists, else FileNotFoundError '<what> not found: <path>'."""
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}")
    return path


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read any image OpenCV reads as RGB uint8 [H, W, 3]; clear errors for the usual mistakes."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"image not found: {path}")
    if os.path.isdir(path):
        raise IsADirectoryError(f"expected an image file, got a directory: {path}")
    if os.path.getsize(path) == 0:
        raise ValueError(f"image file is empty: {path}")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise ValueError(f"cannot read image (not a format OpenCV reads, or corrupt): {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def as_rgb_uint8(image, name: str = "image") -> np.ndarray:
    """Accept a path or an [H, W, 3] / [H, W] array (uint8, or float in [0, 1])."""
    if isinstance(image, (str, os.PathLike)):
        return read_image(image)
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name} must be a path or an [H, W, 3] RGB array, got shape {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise ValueError(f"{name} is too small ({a.shape[0]}x{a.shape[1]}); need at least 8x8 pixels")
    if a.dtype == np.uint8:
        return a
    if np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contains NaN or infinite values")
        return np.clip(np.round(a * 255), 0, 255).astype(np.uint8)
    raise ValueError(f"{name} must be uint8 or float in [0, 1], got dtype {a.dtype}")


def resized_size(h: int, w: int, resize: int | None) -> tuple[int, int]:
    """(h_new, w_new): longest side -> resize (None: unchanged), then floored to multiples of 32."""
    if resize is not None:
        s = resize / max(h, w)
        h, w = int(round(h * s)), int(round(w * s))
    h2, w2 = max(DF, h // DF * DF), max(DF, w // DF * DF)
    return h2, w2


def prepare(rgb: np.ndarray, resize: int | None = 832, *, square: bool = True) -> PreparedImage:
    """Resize (or not) and pad one RGB uint8 image to the model's input protocol."""
    h, w = rgb.shape[:2]
    if resize is None:
        # pad only: grow each side to the next multiple of 32
        nh, nw = -(-h // DF) * DF, -(-w // DF) * DF
        img = rgb.astype(np.float32) / 255
        scale = np.ones(2, np.float32)
        ch, cw = h, w
    else:
        ch, cw = resized_size(h, w, resize)
        img = cv2.resize(rgb, (cw, ch)).astype(np.float32) / 255
        scale = np.array([w / cw, h / ch], np.float32)
        nh, nw = ch, cw
    if square:
        nh = nw = max(nh, nw)
    out = np.zeros((nh, nw, 3), np.float32)
    out[:ch, :cw] = img
    mask = np.zeros((nh, nw), bool)
    mask[:ch, :cw] = True
    return PreparedImage(out, mask, scale, (h, w))


def prepare_to(rgb: np.ndarray, size) -> PreparedImage:
    """Resize one RGB uint8 image to fit (height, width) = `size` (multiples of 32; aspect kept, the
    content floored to multiples of 32 as in `prepare`) and pad it to exactly that size: the input
    protocol of an exported model (`adamatcher_jax.export`)."""
    H, W = size
    if H % DF or W % DF:
        raise ValueError(f"size {H}x{W}: both sides must be multiples of {DF}")
    h, w = rgb.shape[:2]
    s = min(H / h, W / w)
    ch, cw = min(H, max(DF, int(round(h * s)) // DF * DF)), min(W, max(DF, int(round(w * s)) // DF * DF))
    img = cv2.resize(rgb, (cw, ch)).astype(np.float32) / 255
    out = np.zeros((H, W, 3), np.float32)
    out[:ch, :cw] = img
    mask = np.zeros((H, W), bool)
    mask[:ch, :cw] = True
    return PreparedImage(out, mask, np.array([w / cw, h / ch], np.float32), (h, w))
