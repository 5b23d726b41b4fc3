"""``runtime.Bundle``: the one reader of a bundle directory.

    from dex_edge.runtime.bundle import Bundle
    b = Bundle.open("bundles/demo")                  # validates manifest.json; files are hash-checked on use
    g = b.graph("dex", "openvino", "fp32")           # GraphEntry; BundleError listing what the bundle has
    be = b.load_backend(g, "openvino", threads=2)    # verifies every file of the graph, then loads it
    b.input.name, b.input.height, b.input.width      # InputSpec (the default size)
    b.sizes, b.input_at((392, 392))                  # multi-size bundles: every (H, W); the input at one
    b.output_plan("dex").primary.kind                 # "range"; roles/kinds/units of every output, once
    b.camera, b.lut(), b.probe(), b.extenders         # the camera (+ native size), its LUT, the probe

Every file the runtime reads from a bundle goes through :meth:`Bundle.file`: the path must stay inside the bundle
(symlinks are resolved and refused if they leave it), be a regular file listed in the manifest, and match its
size and sha256 (checked once per Bundle, before the first read). Session, ``dex-profile``, ``dex-calib`` and the
export gates all use this class; :data:`dex_edge.runtime.backends.BACKEND_FORMAT` is the one backend→format
table.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from dex_edge.runtime.backends import BACKEND_FORMAT, BACKENDS, Backend, backend_installed, load_backend, unavailable
from dex_edge.runtime.errors import BundleError
from dex_edge.runtime.manifest import (MANIFEST_NAME, PRECISIONS, VARIANTS, GraphEntry, Manifest, read_manifest,
                                       sha256_file)

#: what each primary output kind means for range / depth / points
METRIC_KINDS = ("range", "metric_depth")


@dataclass(frozen=True)
class InputSpec:
    """The graph input: ``name``; (``height``, ``width``) export size; ``layout`` "NCHW"; ``value_range`` of the
    values the graph expects (0–255 RGB); ``resize`` "squash" | "letterbox"; ``pad_value`` RGB 0–255 letterbox
    fill; ``batch`` 1 | "dynamic"."""

    name: str
    height: int
    width: int
    layout: str
    value_range: tuple[float, float]
    resize: str
    pad_value: tuple[float, float, float]
    batch: int | str

    @property
    def size(self) -> tuple[int, int]:
        """(height, width)."""
        return self.height, self.width


@dataclass(frozen=True)
class OutputSpec:
    """One graph output, as the manifest describes it.

    role: "primary" (range / depth / disparity / embedding), "affinity" (mean Extender affinities (B, L, M)) or
    "extra"; kind: "range" | "metric_depth" | "disparity" | "relative_depth" | "embedding" | "affinity" |
    "intrinsics" | "map" | "array"; spatial: a (B, C, H, W) map at the export size (resized back onto the image);
    channels: C of a spatial map (None when the manifest does not say)."""

    name: str
    role: str
    kind: str
    unit: str | None
    spatial: bool
    channels: int | None
    meaning: str


@dataclass(frozen=True)
class OutputPlan:
    """What a variant's graph outputs: every :class:`OutputSpec`, in manifest order, built once per Bundle."""

    variant: str
    outputs: tuple[OutputSpec, ...]

    @property
    def primary(self) -> OutputSpec:
        return next(o for o in self.outputs if o.role == "primary")

    @property
    def affinity(self) -> OutputSpec | None:
        return next((o for o in self.outputs if o.role == "affinity"), None)

    @property
    def extras(self) -> tuple[OutputSpec, ...]:
        return tuple(o for o in self.outputs if o.role == "extra")

    def names(self) -> list[str]:
        return [o.name for o in self.outputs]


@dataclass(frozen=True)
class BundleCamera:
    """The camera a bundle was exported for: a calib model and the native image size it belongs to."""

    model: Any
    width: int
    height: int


def _shape_list(shape: Any) -> list[Any]:
    if isinstance(shape, str):
        return [s.strip() for s in shape.split(",")]
    return list(shape) if isinstance(shape, (list, tuple)) else []


def _is_spatial(shape: list[Any], hw: tuple[int, int]) -> bool:
    if len(shape) != 4:
        return False
    h, w = shape[2], shape[3]
    return (h, w) == ("H", "W") or (isinstance(h, int) and isinstance(w, int) and (h, w) == hw)


def _extra_kind(name: str, meta: dict, spatial: bool) -> str:
    if meta.get("kind"):
        return str(meta["kind"])
    if name == "intrinsics":
        return "intrinsics"
    return "map" if spatial else "array"


class Bundle:
    """A bundle directory, validated. Construct with :meth:`open`."""

    def __init__(self, directory: Path, manifest: Manifest, verify: bool) -> None:
        self.dir = directory
        self.manifest = manifest
        self.verify = verify
        self._root = directory.resolve()
        self._verified: set[str] = set()
        self._lock = threading.Lock()
        self._plans: dict[str, OutputPlan] = {}
        self.input = self._input_spec()

    @classmethod
    def open(cls, directory: str | os.PathLike, verify: bool = True) -> "Bundle":
        """Read and validate ``directory/manifest.json`` (schema version, structure). Files are checked when they
        are used (:meth:`file`: inside the bundle, regular, size, and, with ``verify`` (default), sha256), so a
        Session checks exactly the files its graph, LUT and probe need; :meth:`verify_all` checks every file."""
        d = Path(directory)
        return cls(d, read_manifest(d), verify)

    # --- files -------------------------------------------------------------------------------------------------
    def _resolve(self, name: str) -> Path:
        meta = self.manifest.files.get(name)
        if meta is None:
            raise BundleError(f"{self.dir / MANIFEST_NAME}: file {name!r} is used but not listed in 'files'")
        p = self.dir / name
        try:
            real = p.resolve(strict=True)
        except (FileNotFoundError, RuntimeError):
            raise BundleError(f"{p}: listed in the manifest but missing from the bundle") from None
        if self._root not in real.parents:
            raise BundleError(f"{p}: resolves to {real}, outside the bundle directory {self._root} (a symlink "
                              "out of the bundle); refusing to read it")
        if not real.is_file():
            raise BundleError(f"{p}: not a regular file")
        size = real.stat().st_size
        if size != int(meta["size"]):
            raise BundleError(f"{p}: size {size} bytes, manifest says {meta['size']} (file truncated or replaced)")
        return real

    def file(self, name: str) -> Path:
        """The checked path of bundle file ``name`` (see the module docstring). Raises BundleError naming it."""
        real = self._resolve(name)
        if self.verify and name not in self._verified:
            with self._lock:
                if name not in self._verified:
                    digest = sha256_file(real)
                    want = self.manifest.files[name]["sha256"]
                    if digest != want:
                        raise BundleError(f"{self.dir / name}: sha256 {digest[:12]}… does not match the manifest's "
                                          f"{want[:12]}… (file corrupt or tampered with)")
                    self._verified.add(name)
        return real

    def verify_all(self) -> None:
        """Hash-check every file the manifest lists (``dex-export`` runs this on the bundle it wrote)."""
        for name in self.manifest.files:
            self.file(name)

    # --- graphs ------------------------------------------------------------------------------------------------
    def available(self, variant: str | None = None) -> list[tuple[str, str, str]]:
        """(variant, format, precision) triples present in the bundle."""
        return self.manifest.available(variant)

    @property
    def sizes(self) -> list[tuple[int, int]]:
        """Every input size (H, W) the bundle has graphs for, the default first (one for most bundles)."""
        return self.manifest.sizes

    def resolve_size(self, size: Any, arg: str = "size") -> tuple[int, int]:
        """A fixed size request (None: the default; (H, W) or "HxW") → one of :attr:`sizes`; BundleError naming
        ``arg`` and the sizes otherwise."""
        from dex_edge.runtime.sizes import resolve_size

        return resolve_size(size, self.sizes, str(self.dir), arg)

    def input_at(self, size: tuple[int, int] | None) -> InputSpec:
        """The graph input at ``size`` (None: the default size)."""
        hw = self.resolve_size(size)
        return self.input if hw == self.input.size else replace(self.input, height=hw[0], width=hw[1])

    def graph(self, variant: str, backend: str, precision: str, size: tuple[int, int] | None = None) -> GraphEntry:
        """The graph of ``variant`` for ``backend`` ("onnxruntime" | "openvino") at ``precision`` and ``size``
        ((H, W), None: the default size)."""
        if variant not in VARIANTS:
            raise BundleError(f"variant: {variant!r} is unknown; expected one of {', '.join(VARIANTS)}")
        if precision not in PRECISIONS:
            raise BundleError(f"precision: {precision!r} is unknown; expected one of {', '.join(PRECISIONS)}")
        if backend not in BACKEND_FORMAT:
            raise BundleError(f"backend: {backend!r} is unknown; expected one of {', '.join(BACKENDS)}")
        hw = self.resolve_size(size)
        g = self.manifest.find_graph(variant, BACKEND_FORMAT[backend], precision, hw)
        if g is None:
            raise BundleError(f"{self.dir}: no {variant} graph for backend {backend} ({BACKEND_FORMAT[backend]} "
                              f"format) at precision {precision}{self._at(hw)}; the bundle has "
                              f"(variant/format/precision): {self._have()}")
        return g

    def _at(self, hw: tuple[int, int]) -> str:
        """The size phrase of an error message: empty for a one-size bundle."""
        return f" at size {hw[0]}x{hw[1]}" if len(self.sizes) > 1 else ""

    def _have(self) -> str:
        m = self.manifest
        if len(self.sizes) == 1:
            return ", ".join(f"{v}/{f}/{p}" for v, f, p in self.available()) or "none"
        return ", ".join(f"{g.variant}/{g.format}/{g.precision}@{m.graph_size(g)[0]}x{m.graph_size(g)[1]}"
                         for g in m.graphs)

    @staticmethod
    def backends_for(backend: str) -> list[str]:
        """The installed backends a request means, in preference order: ``"auto"`` → OpenVINO then ONNX Runtime
        (those installed); a name → that one. Raises BackendUnavailableError for unknown or missing ones."""
        from dex_edge.runtime.errors import BackendUnavailableError

        if backend != "auto":
            if backend not in BACKENDS:
                raise BackendUnavailableError(f"backend: {backend!r} is unknown; expected 'auto', "
                                              + ", ".join(repr(b) for b in BACKENDS))
            if not backend_installed(backend):
                raise unavailable(backend)
            return [backend]
        installed = [b for b in ("openvino", "onnxruntime") if backend_installed(b)]
        if not installed:
            raise BackendUnavailableError("no inference backend is installed: pip install onnxruntime "
                                          "and/or pip install openvino")
        return installed

    def text_graph(self, backend: str) -> GraphEntry:
        """A segmentation bundle's text graph for ``backend`` (fp32: text is encoded once per label list)."""
        fmt = BACKEND_FORMAT.get(backend)
        graphs = self.manifest.text_graphs
        g = next((t for t in graphs if t.format == fmt), None)
        if g is None:
            have = ", ".join(f"{t.format}/{t.precision}" for t in graphs) or "none"
            raise BundleError(f"{self.dir}: no text graph for backend {backend} ({fmt} format); the bundle's "
                              f"segmentation.text_graphs have (format/precision): {have}")
        return g

    def pick_backend(self, backend: str, variant: str, precision: str,
                     size: tuple[int, int] | None = None) -> tuple[str, GraphEntry]:
        """Resolve ``backend`` ("auto" → OpenVINO when installed and the bundle has the graph, else ONNX Runtime)
        → (backend name, graph) at ``size`` (None: the default). Raises BackendUnavailableError / BundleError
        with what is available."""
        if backend != "auto":
            if backend not in BACKENDS:
                self.backends_for(backend)                   # raises: unknown backend
            g = self.graph(variant, backend, precision, size)  # what the bundle lacks comes before what is installed
            self.backends_for(backend)
            return backend, g
        hw = self.resolve_size(size)
        installed = self.backends_for("auto")
        for name in installed:
            g = self.manifest.find_graph(variant, BACKEND_FORMAT[name], precision, hw)
            if g is not None:
                return name, g
        raise BundleError(f"{self.dir}: no {variant} graph at precision {precision}{self._at(hw)} for an installed "
                          f"backend ({', '.join(installed)}); the bundle has (variant/format/precision): "
                          f"{self._have()}")

    def load_backend(self, g: GraphEntry, backend: str, threads: int | None = None,
                     inference_precision: str | None = None, options: dict[str, Any] | None = None) -> Backend:
        """Verify every file of ``g`` and load it with ``backend``."""
        for name in g.files:
            self.file(name)
        weights = self.file(g.weights) if g.weights else None
        return load_backend(backend, self.file(g.file), threads, inference_precision, weights_path=weights,
                            options=options)

    # --- input / outputs ---------------------------------------------------------------------------------------
    def _input_spec(self) -> InputSpec:
        inp = self.manifest.input
        vr = inp.get("value_range", [0, 255])
        return InputSpec(name=str(inp.get("name", "image")), height=int(inp["height"]), width=int(inp["width"]),
                         layout=str(inp.get("layout", "NCHW")), value_range=(float(vr[0]), float(vr[1])),
                         resize=str(inp["resize"]), pad_value=self._pad_value(inp), batch=inp.get("batch", 1))

    @staticmethod
    def _pad_value(inp: dict) -> tuple[float, float, float]:
        if inp.get("pad_value") is not None:
            r, g, b = (float(v) for v in inp["pad_value"])
            return r, g, b
        mean = (inp.get("normalization") or {}).get("mean")
        if mean is not None and len(mean) == 3:
            hi = float(inp.get("value_range", [0, 255])[1])
            r, g, b = (float(v) * 255.0 if max(mean) <= 1.0 and hi == 255 else float(v) for v in mean)
            return r, g, b
        return 0.0, 0.0, 0.0

    def output_plan(self, variant: str) -> OutputPlan:
        """The roles, kinds and units of ``variant``'s outputs (built once, from the manifest)."""
        plan = self._plans.get(variant)
        if plan is None:
            plan = self._plans[variant] = self._build_plan(variant)
        return plan

    def _build_plan(self, variant: str) -> OutputPlan:
        m = self.manifest
        by_variant = m.raw.get("outputs_by_variant") or {}
        described: dict[str, dict] = dict(by_variant.get(variant) or (m.outputs if variant == "dex" else {}))
        bb = m.backbone
        embedding = bb.get("output_kind") == "embedding"  # segmentation: DEX graphs keep the embedding output
        primary = "range" if variant == "dex" and not embedding else str(bb.get("output_name", "depth"))
        primary_kind = "range" if variant == "dex" and not embedding else str(bb.get("output_kind", "metric_depth"))
        seg = m.segmentation or {}
        if seg.get("kind") == "class_logits":  # SED: per-class logits on the CLIP grid (both variants)
            primary, primary_kind = str(seg["logits_output"]), "class_logits"
        described.setdefault(primary, {"unit": bb.get("output_unit", "m"), "shape": ["B", 1, "H", "W"]})
        hw = self.input.size
        specs = []
        for name, meta in described.items():
            meta = meta if isinstance(meta, dict) else {}
            shape = _shape_list(meta.get("shape"))
            # an embedding (B, E, H/2, W/2) is not a map at the export size: the segmentation head consumes it
            spatial = (_is_spatial(shape, hw) or name == primary) and not (name == primary and embedding)
            spatial = spatial and not (name == primary and primary_kind == "class_logits")
            ch = shape[1] if spatial and len(shape) == 4 and isinstance(shape[1], int) else None
            if name == primary:
                role, kind = "primary", primary_kind
            elif name == "affinity":
                role, kind, spatial = "affinity", "affinity", False
            else:
                role, kind = "extra", _extra_kind(name, meta, spatial)
            specs.append(OutputSpec(name=name, role=role, kind=kind, unit=meta.get("unit"), spatial=spatial,
                                    channels=ch, meaning=str(meta.get("meaning", name))))
        specs.sort(key=lambda s: {"primary": 0, "affinity": 1}.get(s.role, 2))
        return OutputPlan(variant=variant, outputs=tuple(specs))

    # --- camera, LUT, probe, Extenders ---------------------------------------------------------------------------
    @property
    def camera(self) -> BundleCamera | None:
        """The camera the bundle was exported with (``--camera``), or None."""
        cam = self.manifest.camera
        if cam is None:
            return None
        from dex_edge.calib.cameras import camera_from_dict
        from dex_edge.calib.errors import DexError

        try:
            model = camera_from_dict({k: v for k, v in cam.items() if k not in ("width", "height")})
            return BundleCamera(model, int(cam["width"]), int(cam["height"]))
        except (DexError, KeyError, TypeError, ValueError) as e:
            raise BundleError(f"{self.manifest.path}: field 'camera' is not a valid camera "
                              f"(model + params + width/height): {e}") from None

    def lut(self) -> Any:
        """The bundle camera's ``calib.lut.Lut`` at its native size (checked against the camera), or None."""
        name = self.manifest.lut_file
        cam = self.camera
        if name is None or cam is None:
            return None
        from dex_edge.calib.lut import load_lut

        return load_lut(self.file(name), camera=cam.model, size=(cam.width, cam.height))

    @property
    def extenders(self) -> dict | None:
        """The manifest's Extender section (layers, num_extenders, rank, dims, checkpoint metadata), or None."""
        return self.manifest.extenders

    @property
    def checkpoint_meta(self) -> dict | None:
        """The Extender checkpoint's metadata recorded at export (``extenders.checkpoint``), or None."""
        ext = self.manifest.extenders or {}
        return ext.get("checkpoint")

    def extenders_file(self) -> str | None:
        """The bundle file holding the Extenders (``probe.extenders`` or ``extenders.file``), if any."""
        m = self.manifest
        if isinstance(m.probe, dict) and isinstance(m.probe.get("extenders"), str):
            return m.probe["extenders"]
        if isinstance(m.extenders, dict) and isinstance(m.extenders.get("file"), str):
            return m.extenders["file"]
        return None

    def probe(self) -> Any:
        """The bundle's calibration probe (``calib.probe.Probe``, checked against the Extender section), or None."""
        entry = self.manifest.probe
        if not entry:
            return None
        from dex_edge.calib.probe import load_probe

        ext = self.manifest.extenders or {}
        return load_probe(self.file(entry["file"]), layers=ext.get("layers"), num_extenders=ext.get("num_extenders"))

    @property
    def probe_size(self) -> tuple[int, int] | None:
        """The input size (H, W) the probe's affinities were fitted at (``probe.input_size``; absent: the default
        size), or None without a probe."""
        entry = self.manifest.probe
        if not entry:
            return None
        s = entry.get("input_size")
        return (int(s[0]), int(s[1])) if s else self.input.size

    def __repr__(self) -> str:
        return f"Bundle({str(self.dir)!r}, graphs={len(self.manifest.graphs)})"
