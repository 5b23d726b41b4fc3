"""Where training runs: torchrun's process group, the device, and how many images fit in memory at once."""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from dex_edge.train.errors import TrainError
from dex_edge.train.objective import ConsistencyObjective

# ---------------------------------------------------------------------------------------------------------------
# distributed helpers
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class DistInfo:
    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    initialized_here: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    """Initialise torch.distributed from torchrun's environment when WORLD_SIZE > 1 (else a 1-process info)."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws <= 1:
        return DistInfo()
    import torch.distributed as dist

    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if dist.is_initialized():
        return DistInfo(dist.get_world_size(), dist.get_rank(), local, False)
    backend = "nccl" if device.startswith("cuda") and torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    dist.init_process_group(backend=backend)
    return DistInfo(ws, rank, local, True)


def resolve_device(name: str, dist_info: DistInfo) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise TrainError("--device cuda: no CUDA device is available (use --device cpu)")
        return torch.device("cuda", dist_info.local_rank)
    if name.startswith("cuda:") or name == "cpu":
        return torch.device(name)
    raise TrainError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")


# ---------------------------------------------------------------------------------------------------------------
# memory
# ---------------------------------------------------------------------------------------------------------------
def is_oom(e: BaseException) -> bool:
    """True for CUDA OOM and CPU allocator failures."""
    if isinstance(e, getattr(torch, "OutOfMemoryError", ())):
        return True
    msg = str(e).lower()
    return isinstance(e, (RuntimeError, MemoryError)) and (
        "out of memory" in msg or "can't allocate memory" in msg or "not enough memory" in msg
        or isinstance(e, MemoryError))


def activation_bytes_per_image(objective: ConsistencyObjective, sample: dict[str, torch.Tensor]) -> int:
    """Bytes autograd saves for one image's forward (+ the input tensors), measured with saved-tensor hooks."""
    total = 0

    def pack(t: torch.Tensor):
        nonlocal total
        total += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        parts = objective(sample)
    del parts
    inputs = sum(v.numel() * v.element_size() for v in sample.values())
    return int(total * 1.25 + 4 * inputs)


def available_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    import psutil

    return int(psutil.virtual_memory().available)


def choose_micro_batch(batch: int, per_image: int, available: int, fraction: float) -> int:
    """Largest of batch, batch/2, batch/4, ... whose activations fit ``fraction`` of the available memory."""
    mb = max(1, int(batch))
    budget = max(1, int(available * fraction))
    while mb > 1 and mb * per_image > budget:
        mb = max(1, mb // 2)
    return mb
