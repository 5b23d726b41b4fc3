"""The teacher's training-state side file: what :func:`train.teacher.train_teacher` needs to continue a run that
was stopped (model, Adam, schedule, the batch sampler's generator, step, EMA loss, history, elapsed time).

Written atomically every ``ckpt_every`` steps and read weights-only (``torch.load(weights_only=True)``: tensors,
numbers, strings, lists and dicts only; the numpy generator's state is stored as a JSON string). A resumed run is
bit-identical to an uninterrupted one on the same machine and thread count: the sampler continues the same stream
and the optimizer its moments. The run's configuration is stored with it; resuming with a different one is refused
naming the field, because the result would be neither run.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dex_edge.train.errors import TrainError

TEACHER_STATE_FORMAT = "dex-teacher-state"
TEACHER_STATE_VERSION = 1


def teacher_state_path(out: str | os.PathLike) -> Path:
    """The default side file of a teacher written to ``out``: ``<out>.state``."""
    return Path(str(out) + ".state")


def save_teacher_state(path: str | os.PathLike, *, model, opt, sched, rng: np.random.Generator, step: int,
                       ema: float | None, history: list, elapsed_s: float, config: dict) -> Path:
    """Write the state atomically (temp file in the same folder, then rename)."""
    import torch

    from dex_edge.calib.atomic import atomic_path

    st = {"format": TEACHER_STATE_FORMAT, "version": TEACHER_STATE_VERSION, "step": int(step),
          "ema": None if ema is None else float(ema), "elapsed_s": float(elapsed_s),
          "history": json.dumps(history), "config": json.dumps(config, sort_keys=True),
          "rng": json.dumps(rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
          "model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict()}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(p) as tmp:
        torch.save(st, tmp)
    return p


def load_teacher_state(path: str | os.PathLike, config: dict) -> dict:
    """Read and check a state file against this run's ``config``; raises :class:`TrainError` naming the file and,
    for a configuration mismatch, the field with both values."""
    from dex_edge.train.state import read_state_file

    p = Path(path)
    st = read_state_file(p, TEACHER_STATE_FORMAT, TEACHER_STATE_VERSION, "teacher resume")
    saved = json.loads(st["config"])
    want = json.loads(json.dumps(config, sort_keys=True))
    for key in sorted(set(saved) | set(want)):
        if saved.get(key) != want.get(key):
            raise TrainError(f"teacher resume: {p} was written by a run with {key}={saved.get(key)!r}, this run has "
                             f"{key}={want.get(key)!r}; delete the state file to start over")
    return st


def restore_teacher_state(st: dict, *, model, opt, sched, rng: np.random.Generator) -> dict[str, Any]:
    """Load ``st`` into the live objects; returns ``step``, ``ema``, ``history``, ``elapsed_s``."""
    import torch

    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    sched.load_state_dict(st["sched"])
    rng.bit_generator.state = json.loads(st["rng"])
    torch.set_rng_state(st["torch_rng"])
    return {"step": int(st["step"]), "ema": st["ema"], "history": json.loads(st["history"]),
            "elapsed_s": float(st["elapsed_s"])}
