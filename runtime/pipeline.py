"""The local ``dex-run`` pipeline: a reader thread → the Session → writer threads, with bounded queues.

Decoding (OpenCV, releases the GIL), inference (ONNX Runtime / OpenVINO, release it) and encoding (OpenCV PNG /
MP4, numpy) overlap, and at most ``queue_size`` frames wait between two stages, so memory stays flat however long
the video. Frames that cannot be read or processed are recorded in the :class:`RunSummary` and skipped; a bug
(any other exception) stops the run and propagates. On Ctrl-C / SIGTERM the reader stops, the writer finishes the
file it is writing (every file is atomic) and drops the rest, an unfinished MP4 is removed, and the interrupt
propagates — except for a camera device, where Ctrl-C is how a run ends: the queued frames are written, the MP4
is finished and the summary returned.
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from dex_edge.calib.errors import DexError
from dex_edge.runtime.outputs import FrameWriter, OutputOptions, is_done, remove_stale_temps
from dex_edge.runtime.profiling import current_rss_mb, peak_rss_mb, process_cpu_seconds
from dex_edge.runtime.sources import FrameReader, FrameRef

STAGES = ("read", "pre", "infer", "post", "write")
_END = object()
_MAX_LISTED_FAILURES = 1000


@dataclass
class RunSummary:
    """What a run did. ``frames``: planned; ``processed``: written; ``skipped``: already done (``--resume``);
    ``failures``: ``{"frame", "source", "error"}`` per frame that could not be read or processed (the first
    1000; ``failed`` counts all); ``stages_ms``: per stage {"p50", "p90", "mean", "n"}; ``files_written``: how
    many files, ``outputs``: how many per kind (``range.png``, ``viz.mp4``, ...); ``wall_s``, ``fps``
    (processed frames / wall); ``rss_mb``: "start" (Session loaded), "warm" (after the first frames),
    "samples" ([frames written, MB] every 10 frames after that), "last_sample", "max_sample", "end", "peak"."""

    frames: int = 0
    processed: int = 0
    skipped: int = 0
    failed: int = 0
    failures: list[dict] = field(default_factory=list)
    stages_ms: dict[str, dict] = field(default_factory=dict)
    files_written: int = 0
    outputs: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    fps: float = 0.0
    rss_mb: dict[str, float] = field(default_factory=dict)
    out: str = ""
    interrupted: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.failed == 0

    def add_failure(self, ref_name: str, source: str, error: str) -> None:
        self.failed += 1
        if len(self.failures) < _MAX_LISTED_FAILURES:
            self.failures.append({"frame": ref_name, "source": source, "error": error})

    def add_files(self, rels: Iterable[str]) -> None:
        for rel in rels:
            self.files_written += 1
            parts = rel.rsplit("/", 1)[-1].split(".")
            kind = parts[-1] if parts[-1] == "ply" else ".".join(parts[-2:])
            self.outputs[kind] = self.outputs.get(kind, 0) + 1

    def to_dict(self) -> dict[str, Any]:
        d = {"ok": self.ok, "frames": self.frames, "processed": self.processed, "skipped": self.skipped,
             "failed": self.failed, "failures": self.failures, "stages_ms": self.stages_ms,
             "files_written": self.files_written, "outputs": self.outputs, "out": self.out,
             "wall_s": self.wall_s, "fps": self.fps, "rss_mb": self.rss_mb, "interrupted": self.interrupted}
        d.update(self.extra)
        return d

    def text(self) -> str:
        lines = [f"{self.processed} frame(s) written to {self.out} in {self.wall_s:.1f} s ({self.fps:.2f} fps)"
                 + (f", {self.skipped} already done" if self.skipped else "")
                 + (f", {self.failed} FAILED" if self.failed else "")
                 + (" (interrupted)" if self.interrupted else "")]
        if self.stages_ms:
            lines.append("per frame (ms): " + ", ".join(f"{k} p50 {v['p50']:.1f} p90 {v['p90']:.1f}"
                                                         for k, v in self.stages_ms.items()))
        if self.outputs:
            lines.append("files: " + ", ".join(f"{n} {k}" for k, n in sorted(self.outputs.items())))
        lines += [f"failed: {f['frame']}: {f['error']}" for f in self.failures[:20]]
        if self.failed > 20:
            lines.append(f"... and {self.failed - 20} more failures (see --json)")
        return "\n".join(lines)


def stage_stats(samples: dict[str, list[float]]) -> dict[str, dict]:
    out = {}
    for k, v in samples.items():
        if v:
            a = np.asarray(v)
            out[k] = {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "mean": float(a.mean()),
                      "n": int(a.size)}
    return out


def _put(q: queue.Queue, item: Any, stop: threading.Event) -> bool:
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


class _Worker(threading.Thread):
    """A daemon thread that records the exception that ended it (re-raised by the main thread)."""

    def __init__(self, target: Callable[[], None], name: str) -> None:
        super().__init__(name=name, daemon=True)
        self._fn = target
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._fn()
        except BaseException as e:  # handed to the main thread
            self.error = e


def file_frames(refs: list[FrameRef]) -> Iterator[tuple[FrameRef, np.ndarray | None, str | None, float]]:
    """(ref, rgb, error, read ms) for files and video frames, reading each video sequentially."""
    reader = FrameReader()
    try:
        for ref in refs:
            t = time.perf_counter()
            try:
                rgb, err = reader.read(ref), None
            except DexError as e:
                rgb, err = None, str(e)
            yield ref, rgb, err, (time.perf_counter() - t) * 1e3
    finally:
        reader.close()


def run_pipeline(session: Any, frames: Iterable[tuple[FrameRef, np.ndarray | None, str | None, float]],
                 out_dir: Path, options: OutputOptions, summary: RunSummary, total: int | None = None,
                 progress: bool = True, logger: Any = None, queue_size: int = 4, stop_on_interrupt: bool = False,
                 writers: int = 2) -> RunSummary:
    """Run ``frames`` (from :func:`file_frames` or a device) through ``session`` and write them.

    ``logger``: an object with ``log(ref, rgb, pred)`` (the Rerun recording), called by the writer threads.
    ``stop_on_interrupt``: Ctrl-C ends the run normally (a device); otherwise it propagates after clean-up.
    ``writers``: encoder threads (PNG / npy / PLY encoding releases the GIL, so they use spare cores); MP4
    frames and Rerun logs are still appended in frame order."""
    return _Pipeline(session, out_dir, options, summary, total, progress, logger, queue_size,
                     writers).run(frames, stop_on_interrupt)


class _Pipeline:
    """The threads and queues of one :func:`run_pipeline` call."""

    def __init__(self, session: Any, out_dir: Path, options: OutputOptions, summary: RunSummary,
                 total: int | None, progress: bool, logger: Any, queue_size: int, writers: int) -> None:
        self.session, self.summary, self.logger, self.total = session, summary, logger, total
        self.samples: dict[str, list[float]] = {s: [] for s in STAGES}
        self.q_in: queue.Queue = queue.Queue(maxsize=queue_size)
        self.q_out: queue.Queue = queue.Queue(maxsize=queue_size)
        self.stop_read, self.stop_write = threading.Event(), threading.Event()
        self.writer = FrameWriter(out_dir, options)
        self.n_writers = max(1, int(writers))
        self.lock, self.seq_lock = threading.Lock(), threading.Lock()
        self.pending: dict[int, tuple[FrameRef, np.ndarray | None]] = {}
        self.next_seq = 0
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=summary.skipped, unit="frame", desc="dex-run", dynamic_ncols=True,
                            smoothing=0.1)
        self.rss_warm = self.rss0 = current_rss_mb()
        self.rss_samples: list[tuple[int, float]] = []  # (frames written, RSS MB) every 10 frames once warm
        self.warm_after = max(1, min(30, (total or 300) // 10))  # steady RSS: after the one-time buffers

    def read_loop(self, frames: Iterable) -> None:
        it = iter(frames)
        try:
            for item in it:
                if not _put(self.q_in, item, self.stop_read):
                    return
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
            self.q_in.put(_END)

    def release(self, seq: int, ref: FrameRef, pic: np.ndarray | None) -> None:
        """Frame ``seq`` is done: append every consecutive finished picture to its MP4, in order."""
        with self.seq_lock:
            self.pending[seq] = (ref, pic)
            while self.next_seq in self.pending:
                r, p = self.pending.pop(self.next_seq)
                self.next_seq += 1
                if p is not None:
                    self.writer.add_video_frame(r, p)

    def _failed(self, ref: FrameRef, e: BaseException) -> None:
        with self.lock:
            self.summary.add_failure(ref.name, ref.path, str(e))

    def write_loop(self) -> None:
        while True:
            item = self.q_out.get()
            if item is _END:
                self.q_out.put(_END)  # for the other writer threads
                return
            if self.stop_write.is_set():
                continue
            seq, ref, rgb, pred = item
            t = time.perf_counter()
            pic = None
            try:
                rels, pic = self.writer.write(ref, rgb, pred)
                if self.logger is not None:
                    with self.seq_lock:
                        self.logger.log(ref, rgb, pred)
            except (DexError, OSError) as e:
                self._failed(ref, e)
            else:
                with self.lock:
                    self.summary.processed += 1
                    self.summary.add_files(rels)
                    self.samples["write"].append((time.perf_counter() - t) * 1e3)
                    n = self.summary.processed
                    if n == self.warm_after:
                        self.rss_warm = current_rss_mb()
                    if n >= self.warm_after and n % 10 == 0:
                        self.rss_samples.append((n, current_rss_mb()))
            try:
                self.release(seq, ref, pic)
            except (DexError, OSError) as e:
                self._failed(ref, e)
            if self.bar is not None:
                self.bar.update()

    def run(self, frames: Iterable, stop_on_interrupt: bool) -> RunSummary:
        summary = self.summary
        t0, self.cpu0 = time.perf_counter(), process_cpu_seconds()
        reader_t = _Worker(lambda: self.read_loop(frames), "dex-run-reader")
        writer_ts = [_Worker(self.write_loop, f"dex-run-writer-{i}") for i in range(self.n_writers)]
        for t in (reader_t, *writer_ts):
            t.start()
        interrupted: BaseException | None = None
        try:
            _infer_loop(self.session, self.writer.options.labels, self.q_in, self.q_out, summary, self.samples,
                        self.lock, self.bar,
                        self.stop_read, writer_ts)
        except KeyboardInterrupt as e:
            interrupted = e
            if not stop_on_interrupt:
                self.stop_write.set()
        finally:
            self.stop_read.set()
            _drain(self.q_in)
            self.q_out.put(_END)
            for w in writer_ts:
                w.join()
            reader_t.join(timeout=5.0)
            ok = interrupted is None or stop_on_interrupt
            self.writer.close(ok=ok and all(w.error is None for w in writer_ts))
            if ok:
                summary.add_files(self.writer.finished_videos)
            if self.bar is not None:
                self.bar.close()
        for t in (*writer_ts, reader_t):
            if t.error is not None:
                raise t.error
        if interrupted is not None and not stop_on_interrupt:
            raise interrupted
        summary.interrupted = interrupted is not None
        summary.wall_s = time.perf_counter() - t0
        summary.fps = summary.processed / summary.wall_s if summary.wall_s > 0 else 0.0
        summary.stages_ms = stage_stats(self.samples)
        rs = [m for _, m in self.rss_samples]
        summary.rss_mb = {"start": self.rss0, "warm": self.rss_warm, "warm_after_frames": self.warm_after,
                          "last_sample": rs[-1] if rs else None, "max_sample": max(rs) if rs else None,
                          "end": current_rss_mb(), "peak": peak_rss_mb(),
                          "samples": [[n, m] for n, m in self.rss_samples]}
        summary.extra["cpu_s"] = process_cpu_seconds() - self.cpu0
        return summary


def _drain(q: queue.Queue) -> None:
    try:
        while True:
            q.get_nowait()
    except queue.Empty:
        pass


def _infer_loop(session: Any, labels: tuple[str, ...] | None, q_in: queue.Queue, q_out: queue.Queue, summary: RunSummary,
                samples: dict[str, list[float]], lock: threading.Lock, bar: Any, stop: threading.Event,
                writer_ts: list[threading.Thread]) -> None:
    seq = 0
    while True:
        try:
            item = q_in.get(timeout=0.1)
        except queue.Empty:
            if not all(w.is_alive() for w in writer_ts):
                return  # a writer died: its error is re-raised by the caller
            continue
        if item is _END:
            return
        ref, rgb, err, read_ms = item
        if err is None:
            try:
                pred = session.run(rgb) if labels is None else session.run(rgb, labels=labels)
            except DexError as e:  # a bad image, a camera that does not fit this image
                err = str(e)
        if err is not None:
            with lock:
                summary.add_failure(ref.name, ref.path, err)
            if bar is not None:
                bar.update()
            continue
        with lock:
            samples["read"].append(read_ms)
            for k in ("pre", "infer", "post"):
                samples[k].append(pred.timings_ms[k])
        if not _put(q_out, (seq, ref, rgb, pred), stop):
            return
        seq += 1


def plan_todo(refs: list[FrameRef], out_dir: Path, options: OutputOptions, resume: bool
              ) -> tuple[list[FrameRef], int]:
    """The frames still to do (all, or with ``resume`` those whose files are not all there) and how many are done.
    Removes temp files a killed run left beside the outputs."""
    remove_stale_temps(out_dir, [rel for r in refs for rel in options.all_files(r)])
    if not resume:
        return refs, 0
    todo = [r for r in refs if not is_done(out_dir, options, r)]
    return todo, len(refs) - len(todo)


__all__ = ["RunSummary", "STAGES", "run_pipeline", "file_frames", "plan_todo", "stage_stats"]
