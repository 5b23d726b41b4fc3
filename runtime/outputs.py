"""What ``dex-run`` writes for each frame, and where (every file atomically, via ``dex_edge.calib.atomic``).

For a frame whose outputs are named ``NAME`` (see :mod:`dex_edge.runtime.sources`), ``--save`` picks:

======== ============================================================================================
range    ``NAME.range.png``: 16-bit PNG, millimetres (the ROS / RealSense depth-image convention), 0 = invalid
         (no ray, non-finite, or outside 1 mm … 65.535 m); ``NAME.range.npy``: float32 metres, NaN = invalid
depth    ``NAME.depth.png`` / ``NAME.depth.npy``: z-depth likewise (needs a camera)
points   ``NAME.ply``: binary little-endian PLY of the valid pixels' camera-frame points, coloured from the image
viz      ``NAME.viz.png``: the colourised range with a colour bar in metres (``--viz side``: beside the input);
         for a video or device the pictures go to one ``GROUP.viz.mp4`` instead (``walk.mp4`` → ``walk.viz.mp4``)
affinity ``NAME.affinity.npy``: the mean Extender affinities (L, M) float32
labels   segmentation bundles: ``NAME.labels.png``, the colour-coded labels with a legend (title, a swatch and
         the name of each label; invalid pixels black), and ``NAME.labels.npy``: int32 class indices, -1 invalid
         (``viz`` on a segmentation bundle draws the same picture, so videos get a label MP4)
======== ============================================================================================

``--formats png,npy`` (default both) chooses which of the two map files range and depth get; ``--png-level``
(zlib level 0-9, default 1: the fastest compressing level, with the SUB row filter) trades PNG size for encoding
time (0 stores the pixels unfiltered and uncompressed: several times faster to write, several times larger). A killed run leaves
only whole files (temp files are dot-files beside their target, removed by :func:`remove_stale_temps` when a run
resumes); an MP4 appears under its name only when its video has been processed to the end.
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from dex_edge.calib.atomic import atomic_path
from dex_edge.calib.errors import DexError
from dex_edge.runtime.ply import cloud_from_prediction, ply_bytes
from dex_edge.runtime.sources import FrameRef
from dex_edge.runtime.viz import VIZ_MODES, render_labels, render_viz

SAVE_KINDS = ("range", "depth", "points", "viz", "affinity", "labels")
MAP_FORMATS = ("png", "npy")
DEFAULT_SAVE = ("viz", "range")
SEGMENTATION_SAVE = ("labels",)  # dex-run's default for a segmentation bundle
_MM_MAX = 65535
PNG_LEVEL_DEFAULT = 1
_DEFAULT_MP4_FPS = 30.0


class FrameFailure(DexError, ValueError):
    """A frame whose outputs cannot be made (no depth without a camera, ...): reported and skipped."""


def parse_save(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"viz,range"`` → ("viz", "range"), checked against :data:`SAVE_KINDS`."""
    items = [s.strip().lower() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    bad = [s for s in items if s not in SAVE_KINDS]
    if bad or not items:
        raise DexError(f"--save {text!r}: expected a comma-separated subset of {','.join(SAVE_KINDS)}")
    return tuple(dict.fromkeys(items))


def parse_formats(text: str | Sequence[str]) -> tuple[str, ...]:
    items = [s.strip().lower() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    bad = [s for s in items if s not in MAP_FORMATS]
    if bad or not items:
        raise DexError(f"--formats {text!r}: expected png, npy or png,npy")
    return tuple(dict.fromkeys(items))


@dataclass(frozen=True)
class OutputOptions:
    """save: kinds (:data:`SAVE_KINDS`); formats: map files for range/depth; viz: "range" | "side";
    viz_range: fixed (lo, hi) metres of the colour scale (None: per frame); points_stride: every n-th row and
    column in the PLY; every: the frame step (sets the MP4 frame rate: the video's fps / every); png_level: the
    zlib level of every PNG written (0 = uncompressed … 9 = smallest)."""

    save: tuple[str, ...] = DEFAULT_SAVE
    formats: tuple[str, ...] = MAP_FORMATS
    viz: str = "range"
    viz_range: tuple[float, float] | None = None
    points_stride: int = 1
    every: int = 1
    labels: tuple[str, ...] | None = None  # segmentation: the labels every frame is run with (None: the bundle's)
    png_level: int = PNG_LEVEL_DEFAULT

    def __post_init__(self) -> None:
        parse_save(self.save)
        parse_formats(self.formats)
        if self.viz not in VIZ_MODES:
            raise DexError(f"--viz {self.viz!r}: expected one of {', '.join(VIZ_MODES)}")
        if self.viz_range is not None and not (float(self.viz_range[1]) > float(self.viz_range[0])):
            raise DexError(f"--viz-range {self.viz_range}: expected LO,HI metres with HI > LO")
        if isinstance(self.points_stride, bool) or int(self.points_stride) < 1:
            raise DexError(f"--points-stride {self.points_stride!r}: expected a positive integer")
        if isinstance(self.png_level, bool) or not isinstance(self.png_level, int) or not 0 <= self.png_level <= 9:
            raise DexError(f"--png-level {self.png_level!r}: expected an integer 0 (uncompressed) … 9 (smallest)")

    def frame_files(self, ref: FrameRef) -> list[str]:
        """Paths (relative to ``--out``) of the per-frame files of ``ref``."""
        files = []
        for kind in ("range", "depth"):
            if kind in self.save:
                files += [f"{ref.name}.{kind}.{fmt}" for fmt in self.formats]
        if "points" in self.save:
            files.append(f"{ref.name}.ply")
        if "viz" in self.save and ref.group is None:
            files.append(f"{ref.name}.viz.png")
        if "affinity" in self.save:
            files.append(f"{ref.name}.affinity.npy")
        if "labels" in self.save:
            files += [f"{ref.name}.labels.{fmt}" for fmt in self.formats]
        return files

    def video_file(self, ref: FrameRef) -> str | None:
        """The MP4 a video or device frame's picture goes to (relative to ``--out``), or None."""
        return f"{ref.group}.viz.mp4" if "viz" in self.save and ref.group is not None else None

    def all_files(self, ref: FrameRef) -> list[str]:
        mp4 = self.video_file(ref)
        return self.frame_files(ref) + ([mp4] if mp4 else [])

    def needs_camera(self) -> list[str]:
        return [k for k in ("depth", "points") if k in self.save]


def millimetres_u16(values_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W) metres → uint16 millimetres (rounded); 0 where invalid, non-finite or outside 1 … 65535 mm."""
    mm = np.multiply(values_m, np.float32(1000.0), dtype=np.float32)
    np.rint(mm, out=mm)
    with np.errstate(invalid="ignore"):
        keep = valid & (mm >= 1) & (mm <= _MM_MAX)  # NaN compares False
    mm *= keep
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(mm, copy=False).astype(np.uint16)


def as_float32_map(values_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres, NaN where invalid."""
    return np.where(valid, values_m, np.nan).astype(np.float32)


def png_params(level: int) -> list[int]:
    """OpenCV's PNG parameters for zlib ``level``: the SUB row filter when compressing (on a 1280x800 16-bit range
    map it encodes about 2x faster than OpenCV's default adaptive filter choice for the same size; measured by
    ``benchmarks/run_bench.py``'s outputs), no filter when storing (level 0: filtering would only cost time).
    OpenCV builds without ``IMWRITE_PNG_FILTER`` get their default filter."""
    import cv2

    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level)]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE if level == 0 else cv2.IMWRITE_PNG_FILTER_SUB]
    return params


def write_png(path: Path, img: np.ndarray, level: int = PNG_LEVEL_DEFAULT) -> None:
    """``img`` (H, W) uint16 / uint8 or (H, W, 3) BGR uint8 → a PNG at ``path``, atomically, zlib ``level``
    (:func:`png_params`)."""
    import cv2

    with atomic_path(path) as tmp:
        if not cv2.imwrite(os.fspath(tmp), img, png_params(level)):
            raise OSError(f"{path}: OpenCV could not write the PNG")


def _write_npy(path: Path, arr: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr, allow_pickle=False)


def viz_values(pred: Any) -> tuple[np.ndarray, str]:
    """The map a picture shows: range (else depth), with its legend label."""
    if pred.range_m is not None:
        return pred.range_m, "range (m)"
    if pred.depth_m is not None:
        return pred.depth_m, "depth (m)"
    raise FrameFailure("no metric map to draw: " + "; ".join(pred.notes))


class Mp4Sink:
    """One MP4 (``mp4v``) written to a temp file and renamed onto its name by :meth:`finish`; :meth:`abort`
    (or an error) removes it. Frames are BGR uint8 of one size."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = path
        self.fps = float(fps)
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_path(path))
        self._writer = None
        self.frames = 0

    def add(self, bgr: np.ndarray) -> None:
        import cv2

        if self._writer is None:
            h, w = bgr.shape[:2]
            self._size = (w, h)
            self._writer = cv2.VideoWriter(os.fspath(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self._writer.isOpened():
                raise OSError(f"{self.path}: OpenCV cannot write MP4 (mp4v) video here")
        if (bgr.shape[1], bgr.shape[0]) != self._size:
            raise FrameFailure(f"{self.path}: frame of {bgr.shape[1]}x{bgr.shape[0]} in a {self._size[0]}x"
                               f"{self._size[1]} video")
        self._writer.write(bgr)
        self.frames += 1

    def finish(self) -> None:
        if self._writer is not None:
            self._writer.release()
        if self.frames == 0:
            self.abort()
            return
        self._stack.close()

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        with contextlib.suppress(Exception):
            self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)


@dataclass
class FrameWriter:
    """Writes one frame's files (:meth:`write`) and the MP4s of videos (:meth:`add_video_frame`, in frame
    order; the MP4 of a video is finished when the next group starts or at :meth:`close`)."""

    out_dir: Path
    options: OutputOptions
    _sink: Mp4Sink | None = field(default=None, repr=False)
    _sink_group: str | None = field(default=None, repr=False)
    finished_videos: list[str] = field(default_factory=list)

    def picture(self, rgb: np.ndarray, pred: Any) -> np.ndarray:
        if getattr(pred, "labels", None) is not None:
            return render_labels(rgb, pred.labels, pred.label_names, self.options.viz)
        values, label = viz_values(pred)
        return render_viz(rgb, values, pred.valid, self.options.viz, self.options.viz_range, label)

    def write(self, ref: FrameRef, rgb: np.ndarray, pred: Any) -> tuple[list[str], np.ndarray | None]:
        """Write the per-frame files of ``ref`` → (their paths relative to ``out_dir``, the picture for the
        frame's MP4 or None). Thread-safe (one frame per call); the picture goes to :meth:`add_video_frame`, in
        frame order. Raises FrameFailure."""
        o, out, written = self.options, self.out_dir, []
        for kind, values in (("range", pred.range_m), ("depth", pred.depth_m)):
            if kind not in o.save:
                continue
            if values is None:
                raise FrameFailure(f"no {kind} map: " + "; ".join(pred.notes))
            for fmt in o.formats:
                rel = f"{ref.name}.{kind}.{fmt}"
                if fmt == "png":
                    write_png(out / rel, millimetres_u16(values, pred.valid), o.png_level)
                else:
                    _write_npy(out / rel, as_float32_map(values, pred.valid))
                written.append(rel)
        if "points" in o.save:
            pts = pred.points_m
            if pts is None:
                raise FrameFailure("no points: " + "; ".join(pred.notes))
            xyz, col = cloud_from_prediction(pts, pred.valid, rgb, o.points_stride)
            rel = f"{ref.name}.ply"
            with atomic_path(out / rel) as tmp:
                tmp.write_bytes(ply_bytes(xyz, col, "dex-run: camera frame, metres (x right, y down, z forward)"))
            written.append(rel)
        if "affinity" in o.save:
            if pred.affinity is None:
                raise FrameFailure("no affinity output (not a DEX graph)")
            rel = f"{ref.name}.affinity.npy"
            _write_npy(out / rel, np.asarray(pred.affinity, dtype=np.float32))
            written.append(rel)
        if "labels" in o.save:
            written += self._write_labels(ref, rgb, pred)
        if "viz" not in o.save:
            return written, None
        pic = self.picture(rgb, pred)
        if ref.group is not None:
            return written, pic
        rel = f"{ref.name}.viz.png"
        write_png(out / rel, pic, o.png_level)
        written.append(rel)
        return written, None

    def _write_labels(self, ref: FrameRef, rgb: np.ndarray, pred: Any) -> list[str]:
        if getattr(pred, "labels", None) is None:
            raise FrameFailure("no labels: the bundle is not a segmentation bundle (backbone lseg)")
        written = []
        for fmt in self.options.formats:
            rel = f"{ref.name}.labels.{fmt}"
            if fmt == "png":
                write_png(self.out_dir / rel, render_labels(rgb, pred.labels, pred.label_names, "range"),
                          self.options.png_level)
            else:
                _write_npy(self.out_dir / rel, np.asarray(pred.labels, dtype=np.int32))
            written.append(rel)
        return written

    def add_video_frame(self, ref: FrameRef, pic: np.ndarray) -> None:
        """Append ``pic`` to the MP4 of ``ref.group`` (call in frame order, from one thread at a time)."""
        if self._sink_group != ref.group:
            self.finish_video()
            fps = (ref.fps or _DEFAULT_MP4_FPS) / max(1, self.options.every)
            self._sink, self._sink_group = Mp4Sink(self.out_dir / f"{ref.group}.viz.mp4", fps), ref.group
        assert self._sink is not None
        self._sink.add(pic)

    def finish_video(self) -> None:
        """Finish (rename into place) the MP4 being written, if any."""
        if self._sink is not None:
            self._sink.finish()
            if self._sink.frames:
                self.finished_videos.append(f"{self._sink_group}.viz.mp4")
        self._sink, self._sink_group = None, None

    def close(self, ok: bool = True) -> None:
        """Finish the open MP4 (``ok``), or remove its temp file (an interrupted run)."""
        if ok:
            self.finish_video()
        elif self._sink is not None:
            self._sink.abort()
            self._sink, self._sink_group = None, None


def is_done(out_dir: Path, options: OutputOptions, ref: FrameRef) -> bool:
    """True when every file of ``ref`` (its MP4 included) exists: ``--resume`` skips it."""
    return all((out_dir / rel).is_file() for rel in options.all_files(ref))


def remove_stale_temps(out_dir: Path, rel_paths: Iterable[str]) -> int:
    """Remove temp files a killed run left beside the outputs ``rel_paths`` (``.<file name>.<random><ext>``,
    the names :func:`dex_edge.calib.atomic.atomic_path` uses). Returns how many were removed."""
    by_dir: dict[Path, set[str]] = {}
    for rel in rel_paths:
        p = out_dir / rel
        by_dir.setdefault(p.parent, set()).add(p.name)
    removed = 0
    for d, names in by_dir.items():
        if not d.is_dir():
            continue
        for entry in os.scandir(d):
            n = entry.name
            if not n.startswith(".") or not entry.is_file():
                continue
            # ".<target>.<random><ext>": some prefix of n[1:] ending before a "." is a target name
            cuts = [i for i, c in enumerate(n) if c == "." and i > 1]
            if any(n[1:i] in names for i in cuts):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)
                    removed += 1
    return removed


__all__ = ["SAVE_KINDS", "MAP_FORMATS", "DEFAULT_SAVE", "SEGMENTATION_SAVE", "OutputOptions", "FrameWriter", "FrameFailure", "Mp4Sink",
           "parse_save", "parse_formats", "write_png", "PNG_LEVEL_DEFAULT", "millimetres_u16", "as_float32_map", "is_done", "remove_stale_temps",
           "viz_values"]
