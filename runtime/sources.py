"""What ``dex-run`` reads: image files, folders, glob patterns, videos and camera devices, as a list of frames.

:func:`plan_frames` turns the command line's SOURCE arguments into :class:`FrameRef` s (where to read a frame and
what its outputs are called) before any frame is decoded, so a bad argument is refused before long work starts,
``--resume`` can tell which frames are done, and Ray can hand the references (not the pixels) to its actors.
:func:`read_frame` decodes one reference; :class:`VideoReader` keeps a video open between consecutive frames.

Naming (outputs go to ``--out``/``<name>.<kind>.<ext>``):

* an image file given by name: its stem (``frame_000123.png`` → ``frame_000123``);
* an image found in a folder (``list_images(recursive=True)``) or by a glob pattern: its path relative to the
  folder (the pattern's part before its first wildcard), without the suffix (``rec/a/f1.png`` → ``a/f1``);
* frame ``i`` of a video ``walk.mp4``: ``walk/frame_00000i`` (six digits, the frame's number in the video);
* frame ``i`` of camera device ``d``: ``device<d>/frame_00000i``.

Two inputs that would share a name are refused (``--out`` would be ambiguous). ``--every N`` and
``--start/--end`` (a frame number, or seconds with an ``s`` suffix: ``--start 2.5s``) select frames of every
video and of every folder or glob (an image sequence); seconds need a video (images have no frame rate).
The range is ``start <= frame < end``, every ``N``-th frame from ``start``.

Torch-free: numpy and OpenCV (``cv2.VideoCapture``, FFmpeg back end).
"""
from __future__ import annotations

import glob
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from dex_edge.calib.errors import DexError
from dex_edge.runtime.errors import InputImageError
from dex_edge.runtime.images import IMAGE_EXTS, is_image_file, list_images, read_image_rgb

#: video containers dex-run reads (case-insensitive suffixes)
VIDEO_EXTS = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".wmv")
_GLOB_CHARS = re.compile(r"[*?\[]")
#: how far ahead a VideoReader decodes forward (grab) instead of seeking
_MAX_GRAB_AHEAD = 256


class SourceError(DexError, ValueError):
    """A SOURCE argument, ``--device`` or a frame range that cannot be used (named in the message)."""


@dataclass(frozen=True)
class FrameRef:
    """One frame to process.

    index: position in the run (0-based; results are reported in this order); name: output stem relative to
    ``--out`` (``/``-separated); path: the image or video file ("" for a device); kind: "image" | "video" |
    "device"; frame: the frame's number in its video or device stream (None for images); fps: the video's
    frame rate (None when unknown or for images); group: the video's output stem ("walk"), for its MP4."""

    index: int
    name: str
    path: str
    kind: str
    frame: int | None = None
    fps: float | None = None
    group: str | None = None


# --- frame ranges ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FramePosition:
    """A ``--start``/``--end`` value: a frame number, or seconds (``"2.5s"``)."""

    value: float
    seconds: bool

    @classmethod
    def parse(cls, text: str, arg: str) -> "FramePosition":
        t = str(text).strip().lower()
        try:
            if t.endswith("s"):
                v = float(t[:-1])
                if not math.isfinite(v) or v < 0:
                    raise ValueError
                return cls(v, True)
            v = int(t)
            if v < 0:
                raise ValueError
            return cls(float(v), False)
        except ValueError:
            raise SourceError(f"{arg} {text!r}: expected a frame number (e.g. 120) or seconds (e.g. 4.5s), "
                              "not negative") from None

    def frame(self, fps: float | None, arg: str, what: str) -> int:
        """The first frame at or after this position (seconds → ``ceil(s · fps)``, exact for whole frames)."""
        if not self.seconds:
            return int(self.value)
        if not fps or fps <= 0:
            raise SourceError(f"{arg} {self.value:g}s: {what} has no frame rate; give a frame number instead")
        return int(math.ceil(self.value * fps - 1e-6))


@dataclass(frozen=True)
class FrameRange:
    """``--every``, ``--start``, ``--end`` (None: from the first / to the last frame)."""

    every: int = 1
    start: FramePosition | None = None
    end: FramePosition | None = None

    def __post_init__(self) -> None:
        if isinstance(self.every, bool) or not isinstance(self.every, (int, np.integer)) or self.every < 1:
            raise SourceError(f"--every {self.every!r}: expected a positive integer")

    def frames(self, count: int, fps: float | None, what: str) -> range:
        """The selected frame numbers of a sequence of ``count`` frames."""
        lo = 0 if self.start is None else self.start.frame(fps, "--start", what)
        hi = count if self.end is None else min(count, self.end.frame(fps, "--end", what))
        return range(lo, max(lo, hi), self.every)

    @property
    def is_all(self) -> bool:
        return self.every == 1 and self.start is None and self.end is None


# --- video -----------------------------------------------------------------------------------------------------
def is_video_file(path: str | os.PathLike) -> bool:
    p = Path(path)
    return p.suffix.lower() in VIDEO_EXTS and p.is_file()


@dataclass(frozen=True)
class VideoInfo:
    """frame_count as the container states it (or as counted when it states none), fps (None if unknown),
    width × height."""

    frame_count: int
    fps: float | None
    width: int
    height: int


def video_info(path: str | os.PathLike) -> VideoInfo:
    """Open ``path`` and read its frame count, rate and size. Raises SourceError when OpenCV cannot open it."""
    import cv2

    cap = cv2.VideoCapture(os.fspath(path))
    try:
        if not cap.isOpened():
            raise SourceError(f"SOURCE {path}: cannot open the video (not a format OpenCV's FFmpeg reads, or "
                              "corrupt)")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if n <= 0:  # a stream without a frame count: count by decoding through it once
            while cap.grab():
                n += 1
        return VideoInfo(n, fps if math.isfinite(fps) and fps > 0 else None, w, h)
    finally:
        cap.release()


class VideoReader:
    """Frames of one video by number, efficient for increasing numbers (reads on, decodes forward up to
    256 frames, seeks beyond). A frame that cannot be decoded raises InputImageError naming it; once the stream
    has ended early (a truncated file) every later frame fails at once."""

    def __init__(self, path: str | os.PathLike) -> None:
        import cv2

        self.path = os.fspath(path)
        self._cv2 = cv2
        self._cap = cv2.VideoCapture(self.path)
        if not self._cap.isOpened():
            raise InputImageError(f"{self.path}: cannot open the video")
        self._pos = 0          # number of the frame the next read() returns
        self._ended_at: int | None = None

    def read(self, frame: int) -> np.ndarray:
        """Frame number ``frame`` as H×W×3 uint8 RGB."""
        cap = self._cap
        if self._ended_at is not None and frame >= self._ended_at:
            raise InputImageError(f"{self.path}: frame {frame} cannot be read (the stream ends after frame "
                                  f"{self._ended_at - 1}; file truncated?)")
        if frame < self._pos or frame - self._pos > _MAX_GRAB_AHEAD:
            cap.set(self._cv2.CAP_PROP_POS_FRAMES, frame)
            self._pos = int(cap.get(self._cv2.CAP_PROP_POS_FRAMES))
            if self._pos != frame:
                raise InputImageError(f"{self.path}: cannot seek to frame {frame}")
        while self._pos < frame:
            if not cap.grab():
                self._ended_at = self._pos
                return self.read(frame)
            self._pos += 1
        ok, bgr = cap.read()
        if not ok or bgr is None:
            self._ended_at = self._pos
            raise InputImageError(f"{self.path}: frame {frame} cannot be read (the stream ends after frame "
                                  f"{frame - 1}; file truncated?)")
        self._pos += 1
        return np.ascontiguousarray(bgr[..., ::-1])

    def close(self) -> None:
        self._cap.release()


def open_device(index: int):
    """``cv2.VideoCapture(index)``, checked: SourceError when there is no such camera device."""
    import cv2

    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise SourceError(f"--device {index!r}: expected a camera device index (0, 1, ...)")
    try:  # OpenCV logs its own warnings for a missing device; the error below says it once
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except AttributeError:  # pragma: no cover - OpenCV builds without the logging module
        level = None
    try:
        cap = cv2.VideoCapture(int(index))
    finally:
        if level is not None:
            cv2.utils.logging.setLogLevel(level)
    if not cap.isOpened():
        cap.release()
        raise SourceError(f"--device {index}: no camera device {index} could be opened (cv2.VideoCapture failed; "
                          f"is a camera connected, /dev/video{index} present and readable?)")
    return cap


def device_frames(cap, index: int, start: int = 0) -> Iterator[tuple[FrameRef, np.ndarray | None, str | None]]:
    """Frames of an open device until it stops (or the caller stops iterating, e.g. on Ctrl-C)."""
    i = start
    while True:
        ok, bgr = cap.read()
        ref = FrameRef(index=i - start, name=f"device{index}/frame_{i:06d}", path="", kind="device", frame=i,
                       group=f"device{index}")
        if not ok or bgr is None:
            return
        yield ref, np.ascontiguousarray(bgr[..., ::-1]), None
        i += 1


# --- planning --------------------------------------------------------------------------------------------------
def _glob_root(pattern: str) -> Path:
    parts = Path(pattern).parts
    keep = []
    for part in parts:
        if _GLOB_CHARS.search(part):
            break
        keep.append(part)
    return Path(*keep) if keep else Path(".")


def _stem_of(rel: Path) -> str:
    return rel.with_suffix("").as_posix()


def _select(items: list, frame_range: FrameRange, what: str) -> list:
    return [items[i] for i in frame_range.frames(len(items), None, what)]


def _plan_one(src: str, frame_range: FrameRange) -> list[tuple[str, str, str, int | None, float | None]]:
    """(name, path, kind, frame, fps) tuples of one SOURCE argument."""
    p = Path(src)
    if p.is_dir():
        files = list_images(p, recursive=True, arg="SOURCE")
        files = _select(files, frame_range, f"folder {src}")
        return [(_stem_of(f.relative_to(p)), os.fspath(f), "image", None, None) for f in files]
    if p.is_file():
        if p.suffix.lower() in IMAGE_EXTS:
            return [(p.stem, os.fspath(p), "image", None, None)]
        if p.suffix.lower() in VIDEO_EXTS:
            info = video_info(p)  # SourceError when it cannot be opened: plan_frames reports it as a failure
            frames = frame_range.frames(info.frame_count, info.fps, f"video {src}")
            return [(f"{p.stem}/frame_{i:06d}", os.fspath(p), "video", i, info.fps) for i in frames]
        raise SourceError(f"SOURCE {src}: not an image ({', '.join(IMAGE_EXTS)}) or video "
                          f"({', '.join(VIDEO_EXTS)}) file")
    if _GLOB_CHARS.search(src):
        root = _glob_root(src)
        matches = sorted(Path(m) for m in glob.glob(src, recursive=True))
        images = [m for m in matches if is_image_file(m)]
        videos = [m for m in matches if is_video_file(m)]
        if not images and not videos:
            raise SourceError(f"SOURCE {src}: the pattern matches no image or video files")
        out = [(_stem_of(m.relative_to(root)) if m.is_relative_to(root) else m.stem, os.fspath(m), "image", None,
                None) for m in _select(images, frame_range, f"pattern {src}")]
        for v in videos:
            out += _plan_one(os.fspath(v), frame_range)  # (a corrupt video in a pattern is a usage error)
        return out
    raise SourceError(f"SOURCE {src}: no such file or directory (and not a glob pattern)")


@dataclass
class FramePlan:
    """The frames of a run, and the sources that could not be opened at all (``(source, error)``: a corrupt
    video is reported and skipped like an unreadable frame, not refused as a usage error)."""

    frames: list[FrameRef]
    failures: list[tuple[str, str]]


def _plan_video_safely(src: str, fr: FrameRange, failures: list[tuple[str, str]]) -> list:
    try:
        return _plan_one(src, fr)
    except SourceError as e:
        if Path(src).suffix.lower() in VIDEO_EXTS and Path(src).is_file() and "cannot open the video" in str(e):
            failures.append((src, str(e)))
            return []
        raise


def plan_frames(sources: Sequence[str], frame_range: FrameRange | None = None) -> FramePlan:
    """Every frame of ``sources`` (SOURCE arguments, in order), numbered. Raises SourceError for a source that
    does not exist, matches nothing or is not an image/video, and for two inputs with the same output name; a
    video that cannot be opened goes to ``failures``."""
    fr = frame_range or FrameRange()
    if not sources:
        raise SourceError("SOURCE: give at least one image, folder, glob pattern or video (or --device N)")
    refs: list[FrameRef] = []
    failures: list[tuple[str, str]] = []
    seen: dict[str, str] = {}
    for src in sources:
        for name, path, kind, frame, fps in _plan_video_safely(os.fspath(src), fr, failures):
            where = path if frame is None else f"{path} frame {frame}"
            if name in seen:
                raise SourceError(f"SOURCE: {seen[name]} and {where} would both write outputs named {name!r} in "
                                  "--out; run them separately (or give their folders instead of the files)")
            seen[name] = where
            group = name.rsplit("/", 1)[0] if kind == "video" else None
            refs.append(FrameRef(index=len(refs), name=name, path=path, kind=kind, frame=frame, fps=fps,
                                 group=group))
    return FramePlan(refs, failures)


def _check_jpeg_complete(path: str) -> None:
    """A truncated JPEG decodes to a partly grey image without an error; refuse one whose last 4 KiB hold no
    end-of-image marker (FF D9; entropy-coded data stuffs every FF, so the marker cannot occur inside it)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - 4096))
        tail = f.read()
    if b"\xff\xd9" not in tail:
        raise InputImageError(f"{path}: the JPEG file is truncated or corrupt (no end-of-image marker)")


def read_image_frame(path: str) -> np.ndarray:
    """An image file as H×W×3 uint8 RGB (``read_image_rgb``; truncated JPEGs are refused)."""
    if Path(path).suffix.lower() in (".jpg", ".jpeg"):
        try:
            _check_jpeg_complete(path)
        except OSError as e:
            raise InputImageError(f"{path}: cannot read the image ({e.strerror or type(e).__name__})") from None
    return read_image_rgb(path)


class FrameReader:
    """Reads :class:`FrameRef` s (images and video frames), keeping the current video open between calls."""

    def __init__(self) -> None:
        self._video: VideoReader | None = None

    def read(self, ref: FrameRef) -> np.ndarray:
        """H×W×3 uint8 RGB. Raises InputImageError (a file or frame that cannot be decoded)."""
        if ref.kind == "image":
            return read_image_frame(ref.path)
        if ref.kind == "video":
            if self._video is None or self._video.path != ref.path:
                self.close()
                self._video = VideoReader(ref.path)
            return self._video.read(int(ref.frame or 0))
        raise SourceError(f"frame {ref.name}: a {ref.kind} frame cannot be read again")

    def close(self) -> None:
        if self._video is not None:
            self._video.close()
            self._video = None


__all__ = ["FrameRef", "FramePlan", "FrameRange", "FramePosition", "FrameReader", "VideoReader", "VideoInfo",
           "SourceError", "VIDEO_EXTS", "plan_frames", "video_info", "open_device", "device_frames", "read_image_frame",
           "is_video_file"]
