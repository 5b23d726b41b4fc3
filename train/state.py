"""The training-state side file ``<out>.state``: optimizer, step and batching, written atomically, read weights-only."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from dex_edge.train.errors import TrainError

STATE_SUFFIX = ".state"
STATE_FORMAT = "dex-train-state"
STATE_VERSION = 1

# ---------------------------------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------------------------------
OUT_SUFFIXES = (".pt", ".safetensors")


def check_out_path(out: str | os.PathLike) -> Path:
    """Refuse ``--out`` before any work: it must name a ``.pt`` or ``.safetensors`` file (the checkpoint formats
    :mod:`export.checkpoint` reads) whose folder accepts a new file (or can be created: the nearest existing folder
    above it accepts new entries), and ``<out>.state`` must be writable too. Nothing is created here."""
    from dex_edge.calib.cliutil import check_writable_file
    from dex_edge.calib.errors import DexError

    p = Path(out)
    if p.suffix.lower() not in OUT_SUFFIXES:
        raise TrainError(f"--out {p}: expected a checkpoint path ending in .pt or .safetensors, got "
                         f"{p.suffix or 'no suffix'!r}")
    try:
        check_writable_file(p, "--out", missing_folders_ok=True)
        check_writable_file(state_path(p), "--out (its .state side file)", missing_folders_ok=True)
    except DexError as e:
        raise TrainError(str(e)) from e
    return p


def state_path(out: str | os.PathLike) -> Path:
    """The side file holding optimizer/step state next to the checkpoint: ``<out>.state``."""
    return Path(str(out) + STATE_SUFFIX)


def _atomic_torch_save(obj: Any, path: Path) -> None:
    from dex_edge.calib.atomic import atomic_path

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def read_state_file(path: str | os.PathLike, fmt: str, version: int, who: str, missing_hint: str = "") -> dict:
    """Read a weights-only training state file of format ``fmt`` and ``version`` (dex-train's and the demo
    teacher's); raises TrainError prefixed ``who`` and naming the file."""
    p = Path(path)
    if not p.is_file():
        raise TrainError(f"{who}: no training state at {p}{missing_hint}")
    try:
        st = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any reader failure means a bad file
        raise TrainError(f"{who}: {p} is not a readable weights-only training state ({e})") from e
    if not isinstance(st, dict) or st.get("format") != fmt:
        raise TrainError(f"{who}: {p} is not a {fmt} file (its format field is {st.get('format') if isinstance(st, dict) else None!r})")
    if int(st.get("version", -1)) != version:
        raise TrainError(f"{who}: {p} has state version {st.get('version')}, this reader reads {version}")
    return st


def load_state(path: str | os.PathLike) -> dict:
    """Read a dex-train state file (weights-only; raises TrainError naming the file)."""
    return read_state_file(path, STATE_FORMAT, STATE_VERSION, "--resume",
                           " (it is written next to --out at every checkpoint)")


# fields that must match between the run that wrote a state and the run resuming it
_RESUME_KEYS = ("backbone", "variant", "weights", "images", "layers", "num_extenders", "rank", "batch", "lr",
                "seed", "fov_deg", "camera", "size", "objective", "fill", "k_ranges", "probe_weight")
