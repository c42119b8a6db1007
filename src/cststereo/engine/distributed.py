"""torch.distributed for ``train`` and ``selftrain``: the process group under torchrun, each rank's
share of the global batch, and the collectives the loops need.

A run launched by ``torchrun`` (which sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR`` and ``MASTER_PORT``) joins the process group with NCCL when it trains on CUDA and
gloo otherwise (``--dist-backend`` or ``CSTSTEREO_DIST_BACKEND`` override it). Without those
variables, or with ``WORLD_SIZE=1``, :func:`init_distributed` returns the single-process
:data:`SINGLE` and every method below is the identity, so one code path serves both.

The global batch of a step is the same whatever the number of ranks: rank r computes the
positions :meth:`Dist.share` gives it (contiguous, disjoint, covering the batch); each sample's
random draws are keyed by its global position, and the losses divide by the normaliser of the
whole global batch (:meth:`Dist.global_normaliser`), so DDP's gradient average is the gradient of
the global-batch loss.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import torch

from cststereo.errors import ConfigError, CSTStereoError

ENV_BACKEND = "CSTSTEREO_DIST_BACKEND"
BACKENDS = ("auto", "nccl", "gloo")


def env_rank() -> int:
    """The global rank torchrun gave this process (0 when not launched by torchrun)."""
    try:
        return int(os.environ.get("RANK", "0"))
    except ValueError:
        return 0


def is_main_process() -> bool:
    """True on rank 0 (and in a single-process run): the process that writes files and prints."""
    return env_rank() == 0


@dataclass
class Dist:
    """The process group of a run as the loops see it (``world_size == 1``: a single process)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def share(self, n: int) -> range:
        """The positions of a global batch of ``n`` items that this rank computes."""
        if self.enabled and n < self.world_size:
            raise ConfigError(f"the global batch of {n} is smaller than the {self.world_size} ranks: every rank "
                              "needs at least one sample; raise batch_size or use fewer processes")
        return range(self.rank * n // self.world_size, (self.rank + 1) * n // self.world_size)

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        """Sum of a (detached) tensor over the ranks."""
        if not self.enabled:
            return t
        import torch.distributed as td

        out = t.detach().clone()
        td.all_reduce(out, op=td.ReduceOp.SUM)
        return out

    def global_normaliser(self, local: torch.Tensor, floor: float) -> torch.Tensor:
        """What a loss divides its local sum by so that DDP's average of the ranks' gradients is
        the gradient of (sum over the global batch) / max(global normaliser, floor)."""
        if not self.enabled:
            return local.clamp(min=floor)
        return self.sum(local).clamp(min=floor) / self.world_size

    def mean_logs(self, logs: dict[str, float]) -> dict[str, float]:
        """Each log value averaged over the ranks (the loss: the loss of the global batch)."""
        if not self.enabled or not logs:
            return logs
        keys = sorted(logs)
        vals = self.sum(torch.tensor([float(logs[k]) for k in keys], dtype=torch.float64))
        return {k: float(v) / self.world_size for k, v in zip(keys, vals.tolist())}

    def broadcast(self, obj):
        """``obj`` of rank 0 on every rank (any picklable object)."""
        if not self.enabled:
            return obj
        import torch.distributed as td

        box = [obj]
        td.broadcast_object_list(box, src=0)
        return box[0]

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as td

            td.barrier()

    def check_replicas(self, modules: dict[str, torch.nn.Module]) -> None:
        """Raise unless every module's weights and buffers are bit-identical on all ranks."""
        if not self.enabled:
            return
        import torch.distributed as td

        digests = {name: state_digest(m) for name, m in modules.items()}
        gathered: list = [None] * self.world_size
        td.all_gather_object(gathered, digests)
        for name in modules:
            if len({g[name] for g in gathered}) != 1:
                raise CSTStereoError(f"distributed run: the {name} differs between the ranks; the replicas "
                                     "diverged (report this as a bug)")

    def wrap(self, model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
        """``model`` in DistributedDataParallel when the run has several ranks, else itself."""
        if not self.enabled:
            return model
        from torch.nn.parallel import DistributedDataParallel

        # some configurations leave parameters out of the forward pass (e.g. context heads of
        # unused GRU levels): DDP must not wait for their gradients
        if device.type == "cuda":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
            return DistributedDataParallel(model, device_ids=[device.index], find_unused_parameters=True)
        return DistributedDataParallel(model, find_unused_parameters=True)

    def close(self) -> None:
        if self.owns_group:
            import torch.distributed as td

            td.destroy_process_group()
            self.owns_group = False


SINGLE = Dist()


def state_digest(module: torch.nn.Module) -> str:
    """SHA-256 of a module's state dict (names, dtypes, shapes and bytes)."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def choose_backend(device: str, backend: str | None = None) -> str:
    """NCCL for CUDA devices, gloo otherwise; ``backend`` (or ``$CSTSTEREO_DIST_BACKEND``) overrides."""
    name = (backend or os.environ.get(ENV_BACKEND) or "auto").strip().lower()
    if name not in BACKENDS:
        raise ConfigError(f"distributed backend {name!r} is not one of {', '.join(BACKENDS)}")
    cuda = str(device).startswith("cuda")
    if name == "auto":
        return "nccl" if cuda else "gloo"
    if name == "nccl" and not cuda:
        raise ConfigError("distributed backend nccl needs --device cuda; on CPU use gloo")
    return name


def init_distributed(device: str, backend: str | None = None) -> tuple[Dist, torch.device]:
    """Join torchrun's process group (when launched by it); returns the run's Dist and device.

    Under torchrun a CUDA ``device`` becomes ``cuda:LOCAL_RANK`` (one GPU per process).
    """
    import torch.distributed as td

    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1 and not (td.is_available() and td.is_initialized()):
        return SINGLE, torch.device(device)
    if not td.is_available():
        raise ConfigError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    owns = False
    if not td.is_initialized():
        name = choose_backend(str(dev), backend)
        td.init_process_group(backend=name, init_method="env://")
        owns = True
    return Dist(rank=td.get_rank(), world_size=td.get_world_size(), local_rank=local_rank,
                backend=td.get_backend(), owns_group=owns), dev
