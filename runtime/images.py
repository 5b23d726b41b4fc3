"""Image files: the one folder lister and the one reader (torch-free, OpenCV).

``list_images`` is what ``dex-calib fit --images``, ``dex-export --calib-images``, ``dex-train --images`` and
``dex-run`` use, so every command accepts the same files and says the same thing when there are none.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dex_edge.calib.errors import DexError

#: the image files every command reads (case-insensitive suffixes)
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def is_image_file(path: str | os.PathLike) -> bool:
    """True for a regular file with one of :data:`IMAGE_EXTS`."""
    p = Path(path)
    return p.suffix.lower() in IMAGE_EXTS and p.is_file()


def list_images(directory: str | os.PathLike, recursive: bool = False, arg: str = "--images") -> list[Path]:
    """The image files of ``directory``, sorted by path (recursively with ``recursive``).

    Raises DexError naming ``arg`` when it is not a directory or holds no images."""
    d = Path(directory)
    if not d.is_dir():
        raise DexError(f"{arg} {d}: not a directory")
    it = d.rglob("*") if recursive else d.iterdir()
    files = sorted(p for p in it if is_image_file(p))
    if not files:
        raise DexError(f"{arg} {d}: no images ({', '.join(IMAGE_EXTS)}) in the directory"
                       + (" or below it" if recursive else ""))
    return files


def read_image_rgb(path: str | os.PathLike) -> np.ndarray:
    """H×W×3 uint8 RGB (OpenCV reader; grey images are replicated, alpha dropped). Raises InputImageError."""
    import cv2

    from dex_edge.runtime.errors import InputImageError

    p = Path(path)
    img = cv2.imread(os.fspath(p), cv2.IMREAD_COLOR)
    if img is None:
        raise InputImageError(f"{p}: cannot read the image (missing, or not a format OpenCV reads)")
    return np.ascontiguousarray(img[..., ::-1])
