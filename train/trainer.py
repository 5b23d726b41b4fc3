"""Self-supervised Extender training (paper §3): the loop, memory-aware batching, checkpoints, resume, DDP.

Everything a step does is a function of (seed, step): the samples of step ``s`` are the positions
``[s·B, (s+1)·B)`` of a seeded epoch stream (:class:`train.data.EpochSampler`), and each sample's fisheye
camera is drawn from ``(seed, epoch, index)``. A checkpoint holds the Extenders (``export.checkpoint`` format) and,
beside it in ``<out>.state``, the optimizer state, the step and the batching, so ``resume=True`` continues
bit-exactly (same tensors as an uninterrupted run on the same machine and thread count).

Under ``torchrun`` (``WORLD_SIZE`` > 1) the process group is initialised from the environment, each rank takes
its share of every global batch (DistributedSampler order), the Extender branch is wrapped in
``DistributedDataParallel`` (it registers only the Extender parameters), and rank 0 writes the files.

``--probe-weight`` adds the joint probe term of :mod:`train.probe_term` to each step (single-process). The
held-out :func:`evaluate` lives with the objective (:mod:`train.objective`) and is re-exported here.
"""
from __future__ import annotations

import contextlib
import copy
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch

from dex_edge.calib.errors import DexError
from dex_edge.train.data import EpochSampler, PerspectiveDataset, collate, k_ranges
from dex_edge.train.objective import ConsistencyObjective, FisheyeBranch, evaluate, resolve_objective  # noqa: F401
from dex_edge.train.probe_term import JointProbe

from dex_edge.train.errors import TrainError  # noqa: F401 - re-exported
from dex_edge.train.resources import (activation_bytes_per_image, available_bytes,  # noqa: F401
                                      choose_micro_batch, init_distributed, is_oom, resolve_device)
from dex_edge.train.state import (_RESUME_KEYS, STATE_FORMAT, STATE_VERSION, _atomic_torch_save,  # noqa: F401
                                  check_out_path, load_state, state_path)


@dataclass
class TrainConfig:
    """Everything that defines a training run (saved in the state file and the checkpoint metadata).

    batch is the global batch (split over DDP ranks); micro_batch (None = automatic) is how many images go
    through the backbone at once on a rank; gradients are accumulated to the full batch.
    steps wins over epochs; with neither, 8 epochs (the paper). objective "auto" is the backbone's (embedding for
    a segmentation backbone, else range); num_extenders None is the backbone's default M (12; LSeg 24).
    """

    backbone: str
    images: str
    out: str
    variant: str | None = None
    weights: str | None = None
    backbone_kwargs: dict = field(default_factory=dict)
    layers: list[int] | None = None
    num_extenders: int | None = None              # None: the backbone's default (12; LSeg 24; VNL 72/18/9/4/2)
    rank: int = 20
    steps: int | None = None
    epochs: float | None = None
    batch: int = 32
    micro_batch: int | None = None
    lr: float = 1e-3
    seed: int = 0
    fov_deg: float = 60.0
    camera: str | None = None
    size: tuple[int, int] | None = None          # (H, W); None: the backbone's default size
    objective: str = "auto"
    ckpt_every: int = 500
    resume: bool = False
    workers: int = 0
    device: str = "auto"
    memory_fraction: float = 0.6
    quiet: bool = False
    init_zero_E: bool = False
    fill: tuple[float, float] = (1.0, 1.0)        # fraction of the fisheye inscribed circle the FOV fills
    k_ranges: list | None = None                  # [[lo, hi]] x 4 for k1..k4; None: the paper's
    probe_weight: float = 0.0                     # > 0: train a linear read of the affinities too (train.probe_term)


@dataclass
class TrainResult:
    """Summary of a run (the ``--json`` output)."""

    out: str
    state: str
    steps: int
    is_main: bool
    start_step: int
    epochs: float
    images_seen: int
    final_loss: float | None
    mean_loss_last: float | None
    images_per_s: float | None
    batch: int
    micro_batch: int
    world_size: int
    device: str
    seconds: float
    layers: list[int]
    num_extenders: int
    rank: int
    objective: str
    k_ranges: list[list[float]]
    probe_weight: float = 0.0
    probe_loss_last: float | None = None          # mean joint-probe term over the last 10 steps (standardised k²)
    probe_skill: float | None = None              # 1 - Σ term / Σ mean-k term over the last quarter (held-out R²)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


# ---------------------------------------------------------------------------------------------------------------
# the trainer
# ---------------------------------------------------------------------------------------------------------------
def frozen_backbone_check(adapter) -> None:
    """Assert the backbone is frozen: no backbone parameter requires grad."""
    bad = [n for n, p in adapter.model.named_parameters() if p.requires_grad]
    if bad:
        raise AssertionError(f"backbone parameters require grad (must be frozen): {bad[:5]}")


def _slice(batch: dict[str, torch.Tensor], a: int, b: int) -> dict[str, torch.Tensor]:
    return {k: v[a:b] for k, v in batch.items()}


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class Trainer:
    """Builds backbone, Extenders, data and optimizer from a :class:`TrainConfig`; :meth:`run` trains.

    Attributes after construction: ``adapter`` (frozen backbone), ``stack`` (ExtenderStack), ``branch``
    (FisheyeBranch, DDP-wrapped under torchrun), ``objective``, ``optimizer``, ``dataset``, ``step``.
    ``log`` receives one-line messages (stderr by default, silenced by quiet).
    """

    def __init__(self, config: TrainConfig, *, adapter=None, log: Callable[[str], None] | None = None) -> None:
        from dex_edge.export.backbones import create_backbone
        from dex_edge.export.extender import ExtenderStack

        self.config = c = config
        if c.objective not in ("auto", "range", "feature", "embedding"):
            raise TrainError(f"--objective {c.objective!r}: expected auto, range, feature or embedding")
        for name in ("batch", "num_extenders", "rank"):
            if getattr(c, name) is not None and int(getattr(c, name)) <= 0:
                raise TrainError(f"--{name.replace('_', '-')} {getattr(c, name)}: expected a positive integer")
        if c.lr <= 0 or not math.isfinite(c.lr):
            raise TrainError(f"--lr {c.lr}: expected a positive number")
        if c.steps is not None and c.steps <= 0:
            raise TrainError(f"--steps {c.steps}: expected a positive integer (0 steps would write untrained "
                             "Extenders)")
        if c.epochs is not None and not (c.epochs > 0 and math.isfinite(c.epochs)):
            raise TrainError(f"--epochs {c.epochs}: expected a positive number")
        if not (math.isfinite(c.probe_weight) and c.probe_weight >= 0):
            raise TrainError(f"--probe-weight {c.probe_weight}: expected a number >= 0 (0: the paper's objective only)")
        check_out_path(c.out)
        self.dist = init_distributed(c.device)
        self.device = resolve_device(c.device, self.dist)
        self.notes: list[str] = []
        self._log = log or (lambda m: print(m, file=sys.stderr, flush=True))

        # backbone, frozen
        self.adapter = adapter if adapter is not None else create_backbone(
            c.backbone, variant=c.variant, weights=c.weights, **(c.backbone_kwargs or {}))
        self.adapter.model.requires_grad_(False)
        self.adapter.model.eval()
        self.adapter.model.to(self.device)
        frozen_backbone_check(self.adapter)
        size = tuple(c.size) if c.size is not None else tuple(self.adapter.default_size)
        self.adapter.check_size(int(size[0]), int(size[1]))
        self.size_hw = (int(size[0]), int(size[1]))
        try:
            self.objective_kind = resolve_objective(c.objective, self.adapter)
        except DexError as e:
            raise TrainError(str(e)) from e
        # extenders (M: the one given, else the backbone's default, one per site for the paper's CNNs)
        layers = c.layers if c.layers is not None else self.adapter.default_layers()
        self.stack = ExtenderStack.for_adapter(self.adapter, layers, M=c.num_extenders, d=c.rank, seed=c.seed,
                                               zero_E=c.init_zero_E)
        self.stack.to(self.device)
        self.stack.set_record_affinity(False)
        self.branch_base = FisheyeBranch(self.adapter, self.stack, self.objective_kind)
        if self.dist.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.branch = DDP(self.branch_base, device_ids=ids)
        else:
            self.branch = self.branch_base
        self.objective = ConsistencyObjective(self.branch, self.objective_kind)
        self.probe_head = self._joint_probe()
        extra = list(self.probe_head.parameters()) if self.probe_head is not None else []
        self.optimizer = torch.optim.Adam(list(self.stack.parameters()) + extra, lr=c.lr)

        # data
        if c.batch % self.dist.world_size:
            raise TrainError(f"--batch {c.batch}: must be a multiple of the number of processes "
                             f"({self.dist.world_size})")
        self.local_batch = c.batch // self.dist.world_size
        h, w = self.size_hw
        self.dataset = PerspectiveDataset(c.images, (w, h), camera=c.camera, fov_deg=c.fov_deg, seed=c.seed,
                                          fill=tuple(c.fill), k_ranges=c.k_ranges)
        n = len(self.dataset)
        per_epoch_steps = max(1, math.ceil(n / c.batch))
        if c.steps is not None:
            self.total_steps = int(c.steps)
        else:
            self.total_steps = int(math.ceil((c.epochs if c.epochs is not None else 8.0) * per_epoch_steps))
        self.step = 0
        self.micro_batch: int | None = c.micro_batch
        self.loss_history: list[float] = []

        if c.resume:
            self._resume()

    def _joint_probe(self) -> JointProbe | None:
        """The ``--probe-weight`` head (train.probe_term), or None at weight 0; records affinities when on."""
        if self.config.probe_weight == 0:
            return None
        if self.dist.world_size > 1:
            raise TrainError("--probe-weight: the joint probe term is single-process only (not under torchrun)")
        self.stack.set_record_affinity(True)
        return JointProbe(len(self.stack.layers), self.stack.num_extenders, k_ranges(self.config.k_ranges)
                          ).to(self.device)

    # -- logging -------------------------------------------------------------------------------------------
    def log(self, msg: str) -> None:
        self.notes.append(msg)
        if not self.config.quiet and self.dist.is_main:
            self._log(f"dex-train: {msg}")

    # -- config for the state file ------------------------------------------------------------------------
    def _config_record(self) -> dict:
        c = self.config
        return {"backbone": c.backbone, "variant": self.adapter.variant, "weights": c.weights, "images": c.images,
                "layers": list(self.stack.layers), "num_extenders": self._num_extenders_record(), "rank": c.rank,
                "batch": c.batch, "lr": float(c.lr), "seed": c.seed, "fov_deg": float(c.fov_deg),
                "camera": c.camera, "size": list(self.size_hw), "objective": self.objective_kind,
                "fill": [float(x) for x in c.fill], "k_ranges": k_ranges(c.k_ranges),
                "probe_weight": float(c.probe_weight)}

    @property
    def num_extenders(self) -> int:
        """M of the Extenders being trained (the largest, when it differs per layer)."""
        return self.stack.num_extenders

    def _num_extenders_record(self) -> int | list[int]:
        """M as the state file records it: one int (as always) or, when M differs per layer, one per layer."""
        st = self.stack
        return st.num_extenders if st.uniform_num_extenders else [st.num_extenders_per_layer[i] for i in st.layers]

    def _resume(self) -> None:
        sp = state_path(self.config.out)
        st = load_state(sp)
        mine = self._config_record()
        saved = st.get("config", {})
        for k in _RESUME_KEYS:
            if k in saved and saved[k] != mine[k]:
                raise TrainError(f"--resume {sp}: {k} was {saved[k]!r} when the state was written, now {mine[k]!r}")
        sd = st["stack"]
        own = self.stack.state_dict()
        if set(sd) != set(own):
            raise TrainError(f"--resume {sp}: its Extender tensors {sorted(sd)[:4]}... do not match this stack")
        with torch.no_grad():
            for k, v in own.items():
                if tuple(sd[k].shape) != tuple(v.shape):
                    raise TrainError(f"--resume {sp}: {k} is {tuple(sd[k].shape)}, expected {tuple(v.shape)}")
                v.copy_(sd[k].to(v.device))
        if self.probe_head is not None:
            self.probe_head.load_train_state(st, str(sp))
        self.optimizer.load_state_dict(st["optimizer"])
        self.step = int(st["step"])
        if self.config.micro_batch is None and st.get("micro_batch"):
            self.micro_batch = int(st["micro_batch"])
        self.loss_history = [float(x) for x in st.get("loss_history", [])]
        if "torch_rng" in st:
            torch.set_rng_state(st["torch_rng"])
        self.log(f"resumed from {sp} at step {self.step}")

    # -- checkpoints ---------------------------------------------------------------------------------------
    def training_meta(self, final_loss: float | None) -> dict:
        c = self.config
        return {
            "objective": self.objective_kind, "k_ranges": k_ranges(c.k_ranges), "fill": [float(x) for x in c.fill],
            "steps": int(self.step),
            "final_loss": None if final_loss is None else float(final_loss),
            "loss_history_tail": [float(x) for x in self.loss_history[-20:]],
            "batch": c.batch, "micro_batch": self.micro_batch, "lr": float(c.lr), "optimizer": "adam",
            "seed": c.seed, "images": c.images, "num_images": len(self.dataset), "size": list(self.size_hw),
            "fov_deg": None if c.camera else float(c.fov_deg), "camera": c.camera, "world_size": self.dist.world_size,
            "images_seen": int(self.step * c.batch), "epochs": float(self.step * c.batch / max(1, len(self.dataset))),
            "trainer": "dex-train",
            **({"probe_weight": float(c.probe_weight),
                "probe_loss_tail": self.probe_head.history[-20:],
                "probe_skill": self.probe_head.skill()} if self.probe_head is not None else {}),
        }

    def save_checkpoint(self, final_loss: float | None) -> None:
        """Write ``out`` (export.checkpoint format) and ``out.state`` (rank 0 only), then sync ranks."""
        if self.dist.is_main:
            from dex_edge.export.checkpoint import ExtenderMeta, save_extenders

            out = Path(self.config.out)
            cpu_stack = self.stack if self.device.type == "cpu" else copy.deepcopy(self.stack).cpu()
            state = {
                "format": STATE_FORMAT, "version": STATE_VERSION, "step": int(self.step),
                "micro_batch": int(self.micro_batch or 0),
                "stack": {k: v.detach().cpu().clone() for k, v in self.stack.state_dict().items()},
                "optimizer": self.optimizer.state_dict(), "config": self._config_record(),
                "loss_history": [float(x) for x in self.loss_history], "torch_rng": torch.get_rng_state(),
            }
            if self.probe_head is not None:
                state.update(self.probe_head.train_state())
            _atomic_torch_save(state, state_path(out))
            meta = ExtenderMeta.for_adapter(self.adapter, cpu_stack, training=self.training_meta(final_loss))
            out.parent.mkdir(parents=True, exist_ok=True)
            save_extenders(out, cpu_stack, meta)
        if self.dist.world_size > 1:
            import torch.distributed as dist

            dist.barrier()

    # -- one optimisation step -----------------------------------------------------------------------------
    def _auto_micro_batch(self, sample_batch: dict[str, torch.Tensor]) -> int:
        one = _slice(sample_batch, 0, 1)
        per = activation_bytes_per_image(ConsistencyObjective(self.branch_base, self.objective_kind), one)
        self.optimizer.zero_grad(set_to_none=True)
        avail = available_bytes(self.device)
        mb = choose_micro_batch(self.local_batch, per, avail, self.config.memory_fraction)
        if mb < self.local_batch:
            self.log(f"batch {self.local_batch} needs ~{self.local_batch * per / 2**30:.1f} GiB of activations, "
                     f"{avail / 2**30:.1f} GiB free: running micro-batches of {mb} and accumulating gradients")
        return mb

    def train_step(self, batch: dict[str, torch.Tensor]) -> float:
        """One optimizer step on a (local) batch; returns its mean loss. Halves the micro-batch on OOM."""
        while True:
            mb = int(self.micro_batch or self.local_batch)
            try:
                return self._step_with(batch, mb)
            except Exception as e:  # noqa: BLE001 - OOM handling
                if not is_oom(e):
                    raise
                self.optimizer.zero_grad(set_to_none=True)
                if self.device.type == "cuda":
                    torch.cuda.empty_cache()
                if mb <= 1:
                    raise TrainError(f"out of memory even with one image per forward at {self.size_hw[0]}x"
                                     f"{self.size_hw[1]} (use a smaller --size)") from e
                self.micro_batch = max(1, mb // 2)
                self.log(f"out of memory with micro-batch {mb}: halving to {self.micro_batch}")

    def _step_with(self, batch: dict[str, torch.Tensor], mb: int) -> float:
        self.optimizer.zero_grad(set_to_none=True)
        count = self.objective.valid_count(batch).clamp(min=1.0)
        B = next(iter(batch.values())).shape[0]
        total = torch.zeros((), device=self.device)
        probe_total = torch.zeros((), device=self.device)
        probe_null = torch.zeros((), device=self.device)
        w = float(self.config.probe_weight)
        chunks = [(a, min(B, a + mb)) for a in range(0, B, mb)]
        step_affinities = []
        if self.probe_head is not None and not self.probe_head.ready:   # first step: statistics of this batch
            with torch.no_grad():
                for a, b in chunks:
                    self.objective(_slice(batch, a, b))
                    step_affinities.append(self.stack.affinities())
            self.probe_head.update_stats(torch.cat(step_affinities))
            step_affinities = []
        for j, (a, b) in enumerate(chunks):
            part = _slice(batch, a, b)
            last = j == len(chunks) - 1
            ctx = self.branch.no_sync() if (self.dist.world_size > 1 and not last) else contextlib.nullcontext()
            with ctx:
                parts = self.objective(part)
                loss = parts.total / count
                if self.probe_head is not None:      # affinities of this chunk's fisheye (Extender) pass
                    aff = self.stack.affinities()
                    probe = self.probe_head.loss(aff, part["k"]).sum()
                    step_affinities.append(aff.detach())
                    loss = loss + w * probe / B
                    probe_total = probe_total + probe.detach()
                    probe_null = probe_null + self.probe_head.null_loss(part["k"]).sum()
                loss.backward()
            total = total + parts.total.detach()
        for p in self.stack.parameters():
            if p.grad is not None and not torch.isfinite(p.grad).all():
                raise TrainError(f"non-finite gradient at step {self.step} (try a smaller --lr)")
        self.optimizer.step()
        if self.probe_head is not None:
            self.probe_head.record(float(probe_total / B), float(probe_null / B))
            self.probe_head.update_stats(torch.cat(step_affinities))
        mean = (total / count).detach()
        if self.dist.world_size > 1:                       # log the mean over ranks
            import torch.distributed as dist

            dist.all_reduce(mean)
            mean = mean / self.dist.world_size
        return float(mean)

    # -- the loop --------------------------------------------------------------------------------------------
    def data_iter(self):
        sampler = EpochSampler(len(self.dataset), num_replicas=self.dist.world_size, rank=self.dist.rank,
                               seed=self.config.seed, start=self.step * self.local_batch)
        loader = torch.utils.data.DataLoader(self.dataset, batch_size=self.local_batch, sampler=sampler,
                                             collate_fn=collate, num_workers=int(self.config.workers),
                                             persistent_workers=False)
        return iter(loader)

    def run(self) -> TrainResult:
        """Train to ``total_steps``, checkpointing every ``ckpt_every`` steps and at the end."""
        from tqdm import tqdm

        c = self.config
        start = self.step
        t0 = time.perf_counter()
        frozen_backbone_check(self.adapter)
        if self.total_steps > start:
            it = self.data_iter()
            bar = tqdm(total=self.total_steps, initial=start, disable=c.quiet or not self.dist.is_main,
                       unit="step", dynamic_ncols=True, file=sys.stderr, desc="dex-train")
            images = 0
            t_loop = time.perf_counter()
            try:
                while self.step < self.total_steps:
                    batch = _to(next(it), self.device)
                    if self.micro_batch is None:
                        self.micro_batch = self._auto_micro_batch(batch)
                    loss = self.train_step(batch)
                    self.loss_history.append(loss)
                    self.step += 1
                    images += c.batch
                    rate = images / max(time.perf_counter() - t_loop, 1e-9)
                    extra = {"probe": f"{self.probe_head.history[-1]:.3f}"} if self.probe_head is not None else {}
                    bar.set_postfix(loss=f"{loss:.4f}", img_s=f"{rate:.1f}", **extra)
                    bar.update(1)
                    if c.ckpt_every and self.step % c.ckpt_every == 0 and self.step < self.total_steps:
                        self.save_checkpoint(loss)
            except KeyboardInterrupt:
                self.log(f"interrupted at step {self.step}: writing a checkpoint to resume from")
                self.save_checkpoint(self.loss_history[-1] if self.loss_history else None)
                bar.close()
                raise
            bar.close()
            rate = images / max(time.perf_counter() - t_loop, 1e-9)
        else:
            rate = None
        frozen_backbone_check(self.adapter)
        final = self.loss_history[-1] if self.loss_history else None
        self.save_checkpoint(final)
        tail = self.loss_history[-10:]
        ph = self.probe_head.history if self.probe_head is not None else []
        return TrainResult(
            out=str(c.out), state=str(state_path(c.out)), steps=self.step, is_main=self.dist.is_main,
            start_step=start,
            epochs=self.step * c.batch / max(1, len(self.dataset)), images_seen=self.step * c.batch,
            final_loss=final, mean_loss_last=(sum(tail) / len(tail)) if tail else None, images_per_s=rate,
            batch=c.batch, micro_batch=int(self.micro_batch or self.local_batch), world_size=self.dist.world_size,
            device=str(self.device), seconds=time.perf_counter() - t0, layers=list(self.stack.layers),
            num_extenders=self.stack.num_extenders, rank=int(c.rank), objective=self.objective_kind,
            k_ranges=k_ranges(c.k_ranges), probe_weight=float(c.probe_weight),
            probe_loss_last=(sum(ph[-10:]) / len(ph[-10:])) if ph else None,
            probe_skill=self.probe_head.skill() if self.probe_head is not None else None,
            notes=list(self.notes))

    def close(self) -> None:
        if self.dist.initialized_here:
            import torch.distributed as dist

            dist.destroy_process_group()


def train(config: TrainConfig, **kw) -> TrainResult:
    """Build a :class:`Trainer` and run it."""
    t = Trainer(config, **kw)
    try:
        return t.run()
    finally:
        t.close()
