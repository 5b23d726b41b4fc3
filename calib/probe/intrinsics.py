"""Where fx, fy, cx, cy come from when decoded k becomes a camera (:class:`IntrinsicsPolicy`), and the edge-θ
focal rule.

The probe decodes distortion only. :class:`IntrinsicsPolicy` makes the choice of fx, fy, cx, cy explicit:
``"user"`` (given values), ``"center"`` (principal point at the image centre and the *edge-θ focal rule* below),
or ``"bundle"`` (the bundle camera's intrinsics resized to the image, else the focal convention ``dex-calib fit``
recorded in the manifest's ``probe.intrinsics``; that convention is the rule its synthetic training images were
generated with, so decoding and fitting agree by construction).

Edge-θ focal rule (:func:`edge_theta_focal`): square pixels, principal point ``((w-1)/2, (h-1)/2)`` (pixel-centre
convention), and ``f`` such that the ray at angle ``θ_e = min(theta_edge, fold_margin · θ*(k))`` lands on the
border of the shorter image side: ``f · θ_d(θ_e) = min(w, h) / 2``, with θ_d and the fold θ* of
:mod:`dex_edge.calib.cameras.kannala_brandt` (:func:`kb_theta_d`, :func:`kb_theta_star`)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np

from dex_edge.calib.cameras.kannala_brandt import KannalaBrandt, kb_theta_d, kb_theta_star
from dex_edge.calib.errors import ProbeError


# Defaults of the edge-θ focal rule (also the synthetic-sample convention of ``dex-calib fit``).
DEFAULT_THETA_EDGE_DEG = 45.0
DEFAULT_FOLD_MARGIN = 0.95


def edge_theta(k: Sequence[float], theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
               fold_margin: float = DEFAULT_FOLD_MARGIN) -> float:
    """θ_e (rad) of the edge-θ rule: ``min(theta_edge, fold_margin · θ*(k))``, the ray angle that lands on the
    border of the shorter image side."""
    return min(math.radians(theta_edge_deg), fold_margin * float(kb_theta_star(k)))


def edge_theta_focal(k: Sequence[float], width: int, height: int, theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
                     fold_margin: float = DEFAULT_FOLD_MARGIN) -> float:
    """Focal length (px) of the edge-θ rule: f · θ_d(θ_e) = min(w, h)/2, θ_e = min(θ_edge, fold_margin · θ*).

    >>> from dex_edge.calib.probe import edge_theta_focal
    >>> round(edge_theta_focal([0.0, 0.0, 0.0, 0.0], 640, 480), 6)  # equidistant: f = 240 / (π/4)
    305.577491
    """
    kk = np.asarray(k, dtype=np.float64).reshape(-1)
    if kk.shape != (4,) or not np.all(np.isfinite(kk)):
        raise ProbeError(f"edge_theta_focal: k must be 4 finite numbers k1..k4, got {k!r}")
    if width <= 0 or height <= 0:
        raise ProbeError(f"edge_theta_focal: image size must be positive, got {width}x{height}")
    if not (0 < theta_edge_deg < 180):
        raise ProbeError(f"edge_theta_focal: theta_edge_deg must be in (0, 180), got {theta_edge_deg}")
    theta_e = edge_theta(k, theta_edge_deg, fold_margin)
    td = float(kb_theta_d(theta_e, k))
    if not (td > 0 and math.isfinite(td)):
        raise ProbeError(f"edge_theta_focal: θ_d({theta_e:.4f}) = {td} for k={list(map(float, k))}; "
                         "cannot derive a focal length")
    return 0.5 * min(width, height) / td


@dataclass(frozen=True)
class IntrinsicsPolicy:
    """Where fx, fy, cx, cy come from when decoded k becomes a camera.

    * ``kind="user"``: ``fx, fy, cx, cy`` as given (pixels, pixel-centre convention) for an image of size
      ``size`` (w, h) (None: the decoded image's own size); rescaled if the image differs.
    * ``kind="center"``: cx = (w-1)/2, cy = (h-1)/2, fx = fy = :func:`edge_theta_focal` (``theta_edge_deg``,
      ``fold_margin``).
    * ``kind="bundle"``: the bundle camera's fx, fy, cx, cy (``camera`` = the manifest's camera dict with
      width/height), resized to the image; without a bundle camera the edge-θ rule with the parameters recorded
      in the manifest's ``probe.intrinsics`` (the convention of the fit's synthetic images). Build it with
      :meth:`from_manifest`.
    """

    kind: Literal["bundle", "center", "user"] = "center"
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    size: tuple[int, int] | None = None
    theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG
    fold_margin: float = DEFAULT_FOLD_MARGIN
    camera: dict | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("bundle", "center", "user"):
            raise ProbeError(f"IntrinsicsPolicy: kind must be 'bundle', 'center' or 'user', got {self.kind!r}")
        if self.kind == "user":
            vals = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
            missing = [n for n, v in vals.items() if v is None]
            if missing:
                raise ProbeError(f"IntrinsicsPolicy(kind='user'): {missing} not given; user intrinsics need all of "
                                 "fx, fy, cx, cy (e.g. --fx --fy --cx --cy)")
            for n, v in vals.items():
                if not math.isfinite(float(v)):
                    raise ProbeError(f"IntrinsicsPolicy(kind='user'): {n}={v} is not finite")
            if float(self.fx) <= 0 or float(self.fy) <= 0:
                raise ProbeError(f"IntrinsicsPolicy(kind='user'): fx, fy must be > 0, got {self.fx}, {self.fy}")

    @classmethod
    def user(cls, fx: float, fy: float, cx: float, cy: float,
             size: tuple[int, int] | None = None) -> "IntrinsicsPolicy":
        return cls(kind="user", fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), size=size)

    @classmethod
    def center(cls, theta_edge_deg: float = DEFAULT_THETA_EDGE_DEG,
               fold_margin: float = DEFAULT_FOLD_MARGIN) -> "IntrinsicsPolicy":
        return cls(kind="center", theta_edge_deg=float(theta_edge_deg), fold_margin=float(fold_margin))

    @classmethod
    def from_manifest(cls, manifest_raw: dict) -> "IntrinsicsPolicy":
        """The "bundle" policy of a manifest dict: its camera if it has fx/fy/cx/cy, else ``probe.intrinsics``."""
        cam = manifest_raw.get("camera")
        if isinstance(cam, dict) and all(k in cam for k in ("fx", "fy", "cx", "cy", "width", "height")):
            return cls(kind="bundle", camera=dict(cam))
        rule = (manifest_raw.get("probe") or {}).get("intrinsics") or {}
        if rule and rule.get("rule", "edge_theta") != "edge_theta":
            raise ProbeError(f"manifest probe.intrinsics.rule {rule.get('rule')!r} is not known "
                             "(this dex-edge knows 'edge_theta')")
        return cls(kind="bundle", theta_edge_deg=float(rule.get("theta_edge_deg", DEFAULT_THETA_EDGE_DEG)),
                   fold_margin=float(rule.get("fold_margin", DEFAULT_FOLD_MARGIN)))

    def intrinsics_for(self, k: Sequence[float], width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) for an image of ``width`` x ``height`` whose decoded distortion is ``k``."""
        if self.kind == "user" or (self.kind == "bundle" and self.camera is not None):
            if self.kind == "user":
                fx, fy, cx, cy = float(self.fx), float(self.fy), float(self.cx), float(self.cy)
                src = self.size or (width, height)
            else:
                c = self.camera
                fx, fy, cx, cy = (float(c[n]) for n in ("fx", "fy", "cx", "cy"))
                src = (int(c["width"]), int(c["height"]))
            sx, sy = width / src[0], height / src[1]
            return fx * sx, fy * sy, sx * (cx + 0.5) - 0.5, sy * (cy + 0.5) - 0.5
        f = edge_theta_focal(k, width, height, self.theta_edge_deg, self.fold_margin)
        return f, f, (width - 1) / 2.0, (height - 1) / 2.0

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"kind": self.kind}
        if self.kind == "user":
            d.update(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, size=list(self.size) if self.size else None)
        elif self.kind == "bundle" and self.camera is not None:
            d["camera"] = self.camera
        else:
            d.update(rule="edge_theta", theta_edge_deg=self.theta_edge_deg, fold_margin=self.fold_margin)
        return d

    def camera_for(self, k: Sequence[float], width: int, height: int):
        """A :class:`~dex_edge.calib.cameras.KannalaBrandt` for decoded ``k`` (4,) and an image of ``width`` x
        ``height``."""
        fx, fy, cx, cy = self.intrinsics_for(k, width, height)
        k1, k2, k3, k4 = (float(x) for x in k)
        return KannalaBrandt(fx, fy, cx, cy, k1, k2, k3, k4)
