"""COLMAP ``cameras.txt``, one camera by id: OPENCV_FISHEYE → KannalaBrandt, PINHOLE / SIMPLE_PINHOLE →
Pinhole; the principal point moves from COLMAP's (0.5, 0.5) pixel-centre convention to ours (-0.5)."""
from __future__ import annotations

import re
from typing import Any

from dex_edge.calib.cameras import KannalaBrandt, Pinhole
from dex_edge.calib.io.common import CameraFile, _build, _Ctx, _natural_key, _number, _pick, _positive, _size


_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": ("f cx cy", 3),
    "PINHOLE": ("fx fy cx cy", 4),
    "OPENCV_FISHEYE": ("fx fy cx cy k1 k2 k3 k4", 8),
}
_COLMAP_LINE = re.compile(r"^\s*\d+\s+[A-Za-z_]+\s+\S+\s+\S+")


def _parse_colmap(ctx: _Ctx, text: str, name: Any) -> CameraFile:
    rows: dict[str, tuple[int, list[str]]] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 4:
            raise ctx.error(f"line {lineno}", f"expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {line!r}")
        if tok[0] in rows:
            raise ctx.error(f"line {lineno}", f"camera id {tok[0]} appears twice (first on line {rows[tok[0]][0]})")
        rows[tok[0]] = (lineno, tok)
    if not rows:
        raise ctx.error(None, "no camera lines (expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...')")
    cam_id = _pick(ctx, sorted(rows, key=_natural_key), name, "camera id")
    lineno, tok = rows[cam_id]
    field = f"line {lineno} (camera {cam_id})"
    model = tok[1]

    def integer(s: str, what: str) -> int:
        try:
            return _size(ctx, int(s), f"{field} {what}")
        except ValueError:
            raise ctx.error(f"{field} {what}", f"expected a positive integer, got {s!r}") from None

    width, height = integer(tok[2], "WIDTH"), integer(tok[3], "HEIGHT")
    if model not in _COLMAP_MODELS:
        raise ctx.error(field, f"camera model {model!r} is not supported; supported: {', '.join(_COLMAP_MODELS)}")
    names, n = _COLMAP_MODELS[model]
    if len(tok) - 4 != n:
        raise ctx.error(field, f"expected {n} parameters [{names}] for {model}, got {len(tok) - 4}")
    params: list[float] = []
    for label, s in zip(names.split(), tok[4:]):
        try:
            value = float(s)
        except ValueError:
            raise ctx.error(f"{field} {label}", f"expected a number, got {s!r}") from None
        params.append(_number(ctx, value, f"{field} {label}"))
    if model == "SIMPLE_PINHOLE":
        f = _positive(ctx, params[0], f"{field} f")
        camera = _build(ctx, field, Pinhole, fx=f, fy=f, cx=params[1] - 0.5, cy=params[2] - 0.5)
    else:
        fx = _positive(ctx, params[0], f"{field} fx")
        fy = _positive(ctx, params[1], f"{field} fy")
        cx, cy = params[2] - 0.5, params[3] - 0.5
        if model == "PINHOLE":
            camera = _build(ctx, field, Pinhole, fx=fx, fy=fy, cx=cx, cy=cy)
        else:
            camera = _build(ctx, field, KannalaBrandt, fx=fx, fy=fy, cx=cx, cy=cy,
                            k1=params[4], k2=params[5], k3=params[6], k4=params[7])
    return CameraFile(camera, width, height, ctx.label, "colmap", cam_id)


def _looks_like_colmap(text: str) -> bool:
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        return bool(_COLMAP_LINE.match(line))
    return "# Camera list" in text
