"""Input sizes of a multi-size bundle: parsing a ``size=`` request and the ``size="auto"`` rule.

A bundle exported with ``dex-export --size 266x266,392x392,518x518`` holds one graph per size (see
:mod:`dex_edge.runtime.manifest`); ``Session(size=...)`` picks among them:

* ``None``: the default size (the first one exported, ``input.height/width``);
* ``(H, W)`` or ``"HxW"``: that size, which the bundle must have (else :class:`BundleError` naming ``size`` and
  the sizes it has);
* ``"auto"``: chosen per image by :func:`auto_size`.
"""
from __future__ import annotations

from typing import Any, Sequence

from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.preprocess import make_plan

AUTO = "auto"
AUTO_RULE = ("the smallest size (by H*W) at which the bundle's resize rule puts the image content at least at "
             "its own size in both dimensions (no downscaling), else the largest size")


def size_label(hw: Sequence[int]) -> str:
    """``(392, 518)`` → ``"392x518"``."""
    return f"{int(hw[0])}x{int(hw[1])}"


def sizes_text(sizes: Sequence[Sequence[int]]) -> str:
    return ", ".join(size_label(s) for s in sizes)


def parse_size(value: Any, arg: str = "size") -> tuple[int, int]:
    """``(H, W)`` / ``[H, W]`` / ``"HxW"`` → ``(H, W)``; :class:`BundleError` naming ``arg`` otherwise."""
    hw: Any = value
    if isinstance(value, str):
        parts = value.lower().replace(" ", "").split("x")
        try:
            hw = tuple(int(p) for p in parts)
        except ValueError:
            hw = None
    ok = (isinstance(hw, (tuple, list)) and len(hw) == 2
          and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in hw))
    if not ok:
        raise BundleError(f"{arg}: expected None, 'auto', (H, W) or 'HxW' with positive integers, got {value!r}")
    return int(hw[0]), int(hw[1])


def resolve_size(value: Any, sizes: Sequence[tuple[int, int]], where: str, arg: str = "size") -> tuple[int, int]:
    """A fixed ``size=`` request (None: the default, ``sizes[0]``) → one of ``sizes``, or a BundleError that
    names ``arg``, the request and the sizes the bundle (``where``) has."""
    if value is None:
        return sizes[0]
    hw = parse_size(value, arg)
    if hw not in sizes:
        raise BundleError(f"{arg}: {size_label(hw)} is not a size of {where}; it has {sizes_text(sizes)} "
                          f"(H x W; default {size_label(sizes[0])}), or pass size='auto'")
    return hw


def auto_size(image_hw: tuple[int, int], sizes: Sequence[tuple[int, int]], resize: str) -> tuple[int, int]:
    """The size ``size="auto"`` runs an image of ``image_hw`` (H, W) at: see :data:`AUTO_RULE`. The content
    size is the resize rule's (:func:`~dex_edge.runtime.preprocess.make_plan`): the whole input for "squash",
    the aspect-kept fit for "letterbox"."""
    by_area = sorted(sizes, key=lambda s: (s[0] * s[1], s[0]))
    for s in by_area:
        p = make_plan(image_hw, s, resize)
        if p.content_h >= image_hw[0] and p.content_w >= image_hw[1]:
            return s
    return by_area[-1]


__all__ = ["AUTO", "AUTO_RULE", "auto_size", "parse_size", "resolve_size", "size_label", "sizes_text"]
