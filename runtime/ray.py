"""Batch inference on Ray: the same frames and files as the local ``dex-run``, spread over a cluster's CPUs.

    from dex_edge.runtime.ray import predict
    summary = predict("bundles/demo", ["recordings/"], "out/", camera="cam.json", threads=1, actors=8)

The driver plans the frames (:func:`dex_edge.runtime.sources.plan_frames`: paths and frame numbers, no pixels)
and builds a Ray Dataset of those references. ``map_batches`` runs :class:`FramePredictor`, a callable class:
each actor loads one :class:`~dex_edge.runtime.session.Session` (which verifies the sha256 of every bundle file it
uses before loading), then reads its frames with the same reader as the local path (OpenCV; not Ray's image
reader, whose decoder differs), runs them and writes their files with the same
:class:`~dex_edge.runtime.outputs.FrameWriter` straight into ``out`` (atomically). Only small result rows (name,
files, error, timings) travel back. So the bundle, the sources and ``out`` must be paths every worker sees: a
shared file system, or the job's working directory shipped with ``ray job submit --working-dir``.

Fault tolerance: actors are restarted and their batches retried (Ray Data's actor-pool defaults,
``max_restarts=-1`` and ``max_task_retries=-1``; a test kills an actor mid-run);
a batch whose actor died is redone by another, and since every file is written atomically under a name fixed by
the frame, a frame ends up written exactly once whatever was retried. The driver checks that every frame came
back exactly once and removes the temp files a killed actor left.

Videos: each row is one frame; an actor keeps its video open and decodes forward
(:class:`~dex_edge.runtime.sources.VideoReader`), so consecutive frames in a batch cost one decode each. The
pictures of video frames are staged as PNGs under ``out/.dex-run-staging`` and the driver encodes each video's
MP4 from them, in order, at the end.

Results are bit-identical to the local path with the same ``threads`` (a test checks it); ``ray`` is imported
only when :func:`predict` runs (extra ``ray``: ``pip install 'dex-edge[ray]'``).
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dex_edge.calib.errors import DexError
from dex_edge.runtime.outputs import (DEFAULT_SAVE, MAP_FORMATS, FrameWriter, Mp4Sink, OutputOptions, write_png,
                                      remove_stale_temps)
from dex_edge.runtime.pipeline import STAGES, RunSummary, plan_todo, stage_stats
from dex_edge.runtime.sources import FramePosition, FrameRange, FrameReader, FrameRef, plan_frames

STAGING = ".dex-run-staging"


def _row(ref: FrameRef) -> dict[str, Any]:
    """A FrameRef as a Ray Dataset row (no nulls: Arrow columns stay typed)."""
    return {"index": ref.index, "name": ref.name, "path": ref.path, "kind": ref.kind,
            "frame": -1 if ref.frame is None else int(ref.frame), "fps": 0.0 if ref.fps is None else float(ref.fps),
            "group": ref.group or ""}


def _ref(batch: dict[str, np.ndarray], i: int) -> FrameRef:
    frame, fps, group = int(batch["frame"][i]), float(batch["fps"][i]), str(batch["group"][i])
    return FrameRef(index=int(batch["index"][i]), name=str(batch["name"][i]), path=str(batch["path"][i]),
                    kind=str(batch["kind"][i]), frame=None if frame < 0 else frame, fps=fps or None,
                    group=group or None)


class FramePredictor:
    """The per-actor callable of :func:`predict`: one Session, one reader, one writer.

    ``session_kwargs`` go to :class:`~dex_edge.runtime.session.Session` (backend, precision, threads, camera,
    variant; ``verify`` stays True). ``options``: :class:`OutputOptions` fields."""

    def __init__(self, bundle: str, out: str, options: dict[str, Any], session_kwargs: dict[str, Any]) -> None:
        from dex_edge.runtime.session import Session

        self.session = Session(bundle, **session_kwargs)
        self.out = Path(out)
        self.writer = FrameWriter(self.out, OutputOptions(**options))
        self.reader = FrameReader()
        self.pid = os.getpid()

    def _one(self, ref: FrameRef) -> tuple[list[str], str, dict[str, float]]:
        times: dict[str, float] = {}
        t = time.perf_counter()
        try:
            rgb = self.reader.read(ref)
            times["read"] = (time.perf_counter() - t) * 1e3
            pred = self.session.run(rgb)
            times.update(pred.timings_ms)
            t = time.perf_counter()
            files, pic = self.writer.write(ref, rgb, pred)
            if pic is not None:  # a video frame's picture: staged for the MP4 the driver encodes
                write_png(self.out / STAGING / f"{ref.name}.png", pic, self.writer.options.png_level)
            times["write"] = (time.perf_counter() - t) * 1e3
            return files, "", times
        except (DexError, OSError) as e:
            return [], str(e) or type(e).__name__, times

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        n = len(batch["index"])
        files, errors, done = [], [], []
        stage_cols: dict[str, list[float]] = {s: [] for s in STAGES}
        for i in range(n):
            fs, err, times = self._one(_ref(batch, i))
            files.append("\n".join(fs))
            errors.append(err)
            done.append(time.time())
            for s in STAGES:
                stage_cols[s].append(float(times.get(s, np.nan)))
        out = {"index": np.asarray(batch["index"], dtype=np.int64), "files": np.asarray(files, dtype=object),
               "error": np.asarray(errors, dtype=object), "pid": np.full(n, self.pid, dtype=np.int64),
               "done_at": np.asarray(done, dtype=np.float64)}
        out.update({f"{s}_ms": np.asarray(v, dtype=np.float64) for s, v in stage_cols.items()})
        return out


def _ray_init(address: str | None, init_kwargs: dict[str, Any] | None) -> float:
    """Connect to (or start) Ray unless it is running; returns the seconds it took (0 when already running)."""
    import ray

    if ray.is_initialized():
        return 0.0
    t = time.perf_counter()
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    kw.update(init_kwargs or {})
    if address and address != "local":
        kw["address"] = address
    ray.init(**kw)
    return time.perf_counter() - t


def _assemble_videos(out: Path, refs: list[FrameRef], ok_names: set[str], options: OutputOptions) -> list[str]:
    """Encode each video's MP4 from its staged pictures (frame order), then remove the staging folder."""
    import cv2

    written = []
    groups: dict[str, list[FrameRef]] = {}
    for r in refs:
        if r.group is not None:
            groups.setdefault(r.group, []).append(r)
    for group, members in groups.items():
        fps = (members[0].fps or 30.0) / max(1, options.every)
        sink = Mp4Sink(out / f"{group}.viz.mp4", fps)
        try:
            for r in members:
                if r.name in ok_names:
                    sink.add(cv2.imread(os.fspath(out / STAGING / f"{r.name}.png"), cv2.IMREAD_COLOR))
            sink.finish()
        except BaseException:
            sink.abort()
            raise
        if sink.frames:
            written.append(f"{group}.viz.mp4")
    shutil.rmtree(out / STAGING, ignore_errors=True)
    return written


def predict(bundle: str | os.PathLike, sources: Sequence[str], out: str | os.PathLike, *,
            save: Sequence[str] = DEFAULT_SAVE, formats: Sequence[str] = MAP_FORMATS, viz: str = "range",
            viz_range: tuple[float, float] | None = None, points_stride: int = 1, png_level: int = 1, camera: Any = None,
            backend: str = "auto", precision: str = "fp32", variant: str = "dex", threads: int = 1,
            size: Any = None, every: int = 1, start: str | None = None, end: str | None = None, resume: bool = False,
            actors: int | None = None, num_cpus: float | None = None, batch_size: int = 4,
            address: str | None = None, init_kwargs: dict[str, Any] | None = None,
            progress: bool = False, options: OutputOptions | None = None) -> RunSummary:
    """Run ``bundle`` over ``sources`` on Ray and write the local path's files into ``out``.

    What is written: ``options`` (an :class:`OutputOptions`, as dex-run builds it), or, without it, the output
    keywords ``save`` … ``png_level`` and ``every``, which build one.

    ``threads``: intra-op threads of each actor's Session; ``num_cpus``: CPUs Ray reserves per actor (default
    ``threads``); ``actors``: how many (default: the cluster's CPUs // ``num_cpus``); ``batch_size``: frames per
    ``map_batches`` call. ``address``: a cluster address (``ray.init(address=...)``; None or "local" starts a
    local instance, or joins the one ``RAY_ADDRESS`` names); an already-initialised Ray is used as it is.
    ``camera``: a camera file path every worker sees, or a calib camera object. Returns a
    :class:`~dex_edge.runtime.pipeline.RunSummary` (``extra["ray"]``: actors, worker pids, start-up seconds)."""
    from dex_edge.runtime.bundle import Bundle

    if options is None:
        options = OutputOptions(save=tuple(save), formats=tuple(formats), viz=viz,
                                viz_range=None if viz_range is None else tuple(viz_range),
                                points_stride=points_stride, every=every, png_level=png_level)
    every = options.every
    frange = FrameRange(every, None if start is None else FramePosition.parse(start, "--start"),
                        None if end is None else FramePosition.parse(end, "--end"))
    b = Bundle.open(bundle, verify=False)  # refuse a bad bundle here; every worker verifies the hashes
    if size is not None and not (isinstance(size, str) and size.strip().lower() == "auto"):
        b.resolve_size(size, arg="--size")  # a size the bundle lacks is refused before Ray starts
    if options.needs_camera() and camera is None and b.camera is None and not b.manifest.probe:
        raise DexError(f"--save {','.join(options.needs_camera())} needs a camera: give --camera FILE (the bundle "
                       "has none and no probe to decode one)")
    plan = plan_frames(sources, frange)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    todo, skipped = plan_todo(plan.frames, out_dir, options, resume)
    summary = RunSummary(frames=len(plan.frames), skipped=skipped, out=os.fspath(out_dir))
    for src, err in plan.failures:
        summary.add_failure(src, src, err)
    t0 = time.perf_counter()
    init_s = _ray_init(address, init_kwargs)
    if not todo:
        summary.extra["ray"] = {"init_s": init_s, "actors": 0}
        return summary
    import ray

    cpus = float(num_cpus if num_cpus is not None else threads)
    n_actors = actors or max(1, int(ray.cluster_resources().get("CPU", 1) // cpus))
    n_actors = max(1, min(n_actors, len(todo)))
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = bool(progress)
    ds = ray.data.from_items([_row(r) for r in todo])
    session_kwargs = {"backend": backend, "precision": precision, "threads": threads, "camera": camera,
                      "variant": variant, "size": size}
    opt_dict = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}  # every field, one owner
    ctor = {"bundle": os.fspath(bundle), "out": os.fspath(out_dir), "options": opt_dict,
            "session_kwargs": session_kwargs}
    result = ds.map_batches(FramePredictor, fn_constructor_kwargs=ctor, batch_size=batch_size, batch_format="numpy",
                            compute=ray.data.ActorPoolStrategy(size=n_actors), num_cpus=cpus)
    rows = _take_all(result)
    _collect(summary, rows, todo, out_dir, options)
    summary.wall_s = time.perf_counter() - t0
    summary.fps = summary.processed / summary.wall_s if summary.wall_s > 0 else 0.0
    pids = sorted({int(r["pid"]) for r in rows})
    summary.extra["ray"] = {"init_s": init_s, "actors": n_actors, "cpus_per_actor": cpus, "threads": threads,
                            "batch_size": batch_size, "worker_pids": pids,
                            "done_at": sorted(float(r["done_at"]) for r in rows)}
    return summary


def _take_all(ds: Any) -> list[dict]:
    """Execute ``ds``; a worker that cannot start because of a user error (a bundle file whose hash does not
    match, a camera file that cannot be read) becomes that error, not a wall of Ray tracebacks."""
    import re

    import ray

    try:
        return ds.take_all()
    except ray.exceptions.RayError as e:
        found = re.findall(r"dex_edge\.[\w.]+\.(\w+Error): ([^\n]+)", str(e))
        if not found:
            raise
        kind, message = found[-1]
        raise DexError(f"a Ray worker could not start: {kind}: {message}") from None


def _collect(summary: RunSummary, rows: list[dict], todo: list[FrameRef], out_dir: Path,
             options: OutputOptions) -> None:
    """Fold the result rows into ``summary``: every frame exactly once (duplicates and losses are reported)."""
    by_index: dict[int, dict] = {}
    duplicates = 0
    for r in rows:
        i = int(r["index"])
        duplicates += i in by_index
        by_index[i] = r
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    ok_names: set[str] = set()
    for ref in todo:
        r = by_index.get(ref.index)
        if r is None:
            summary.add_failure(ref.name, ref.path, "lost: no result came back from Ray")
            continue
        if r["error"]:
            summary.add_failure(ref.name, ref.path, str(r["error"]))
            continue
        summary.processed += 1
        ok_names.add(ref.name)
        summary.add_files([f for f in str(r["files"]).split("\n") if f])
        for s in STAGES:
            v = float(r[f"{s}_ms"])
            if np.isfinite(v):
                samples[s].append(v)
    summary.stages_ms = stage_stats(samples)
    summary.extra["duplicates"] = duplicates
    if "viz" in options.save and any(r.group is not None for r in todo):
        summary.add_files(_assemble_videos(out_dir, todo, ok_names, options))
    remove_stale_temps(out_dir, [rel for r in todo for rel in options.all_files(r)])


__all__ = ["predict", "FramePredictor"]
