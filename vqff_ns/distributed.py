"""Several processes on one job with torch.distributed: one rank per GPU (or per CPU process), launched by torchrun.

Global quantization is per batch, so a scene's batches are independent: each rank renders and quantizes its share
of the batches (:meth:`DistributedContext.shard`), writes their shards into the shared work dir, and rank 0
assembles the file once every rank is done. A query splits the codebook's rows across ranks
(:meth:`DistributedContext.row_range`) and gathers the scores. A single process (no torchrun, or a world of one)
makes no process group at all and every helper here is a no-op, so library code calls them unconditionally.

The work dir (``<output>.parts/``) must be on a filesystem every rank sees (one host: any local disk; several
hosts: NFS, Lustre, ...). Rank 0 writes a token there that the other ranks must read back before any work starts,
so a non-shared folder fails at once with a message, not after the render.

``torch.distributed`` is imported only when a process group is made (importing this module stays cheap).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import torch

from vqff_ns.errors import DistributedError

T = TypeVar("T")

BACKENDS = ("nccl", "gloo")
"""torch.distributed backends we run on: nccl (CUDA) and gloo (CPU, and CUDA as a fallback)."""

COLLECTIVE_TIMEOUT_S = 2 * 3600.0
"""How long a collective waits. Collectives sit only at phase boundaries, where ranks wait for the slowest one (its
last batch, then rank 0 assembling the file), which can outlast torch's defaults (10 minutes for nccl)."""


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in a torchrun job; a world of one is a plain single process (no process group)."""

    rank: int = 0
    """Global rank (torchrun's RANK)."""
    world_size: int = 1
    """Number of processes (WORLD_SIZE)."""
    local_rank: int = 0
    """Rank on this host (LOCAL_RANK); the CUDA device index of this rank."""
    backend: str | None = None
    """Backend of the process group; None when there is none (single process)."""

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: assembles files, writes outputs, shows progress."""
        return self.rank == 0

    # ------------------------------------------------------------------ work split
    def shard(self, items: Sequence[T]) -> list[T]:
        """This rank's items: every world_size-th, starting at its rank (round robin, deterministic)."""
        return list(items[self.rank :: self.world_size])

    def row_range(self, n: int) -> tuple[int, int]:
        """This rank's contiguous block ``[lo, hi)`` of ``n`` rows (sizes differ by at most one)."""
        base, extra = divmod(n, self.world_size)
        lo = self.rank * base + min(self.rank, extra)
        return lo, lo + base + (1 if self.rank < extra else 0)

    def device(self, requested: str | torch.device) -> torch.device:
        """The device this rank computes on: a CUDA request means ``cuda:LOCAL_RANK`` under torchrun."""
        device = torch.device(requested)
        if not self.is_distributed or device.type != "cuda":
            return device
        if device.index is not None and device.index != self.local_rank:
            raise DistributedError(
                f"device {str(device)!r} asked for under torchrun, where every rank computes on cuda:LOCAL_RANK "
                f"(this rank: cuda:{self.local_rank}); pass --device cuda"
            )
        return torch.device("cuda", self.local_rank)

    # ------------------------------------------------------------------ collectives (no-ops in one process)
    def barrier(self) -> None:
        if self.is_distributed:
            import torch.distributed as dist

            if self.backend == "nccl":
                dist.barrier(device_ids=[self.local_rank])
            else:
                dist.barrier()

    def broadcast_object(self, obj: T, src: int = 0) -> T:
        """``obj`` of rank ``src`` on every rank (picklable objects)."""
        if not self.is_distributed:
            return obj
        import torch.distributed as dist

        box = [obj if self.rank == src else None]
        dist.broadcast_object_list(box, src=src, device=self._comm_device())
        return box[0]

    def all_gather_object(self, obj: Any) -> list[Any]:
        """Every rank's ``obj``, in rank order, on every rank."""
        if not self.is_distributed:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def all_gather_rows(self, tensor: torch.Tensor) -> torch.Tensor:
        """Concatenation over ranks (in rank order) of each rank's rows; the row counts may differ.

        Returned on ``tensor``'s device. NCCL moves CUDA tensors; gloo goes through host memory.
        """
        if not self.is_distributed:
            return tensor
        import torch.distributed as dist

        comm = self._comm_device()
        counts = torch.tensor([tensor.shape[0]], dtype=torch.long, device=comm)
        all_counts = [torch.zeros_like(counts) for _ in range(self.world_size)]
        dist.all_gather(all_counts, counts)
        sizes = [int(c.item()) for c in all_counts]
        padded = torch.zeros((max(sizes), *tensor.shape[1:]), dtype=tensor.dtype, device=comm)
        padded[: tensor.shape[0]] = tensor.to(comm)
        parts = [torch.empty_like(padded) for _ in range(self.world_size)]
        dist.all_gather(parts, padded)
        return torch.cat([p[:s] for p, s in zip(parts, sizes, strict=True)]).to(tensor.device)

    @contextlib.contextmanager
    def collective_errors(self) -> Iterator[None]:
        """Runs the body on every rank; when any rank raises, every rank raises (a collective at the end).

        The failing rank re-raises its own exception; the others raise :class:`DistributedError` naming it, instead
        of waiting forever at the next collective. Python exceptions only: a killed process is torchrun's to handle.
        """
        try:
            yield
        except Exception as e:
            self._exchange(e)
            raise
        else:
            self._exchange(None)

    def _exchange(self, error: BaseException | None) -> None:
        if not self.is_distributed:
            return
        message = None if error is None else f"{type(error).__name__}: {error}"
        failed = [(r, m) for r, m in enumerate(self.all_gather_object(message)) if m is not None]
        if error is None and failed:
            rank, msg = failed[0]
            raise DistributedError(f"rank {rank} of {self.world_size} failed ({msg}); rank {self.rank} stopped too")

    def _comm_device(self) -> torch.device:
        return torch.device("cuda", self.local_rank) if self.backend == "nccl" else torch.device("cpu")


SINGLE_PROCESS = DistributedContext()
_current = SINGLE_PROCESS
_owns_group = False


def current() -> DistributedContext:
    """The context made by :func:`init_distributed` in this process (a single process before that)."""
    return _current


def torchrun_env() -> tuple[int, int, int, int] | None:
    """(RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE) from torchrun's environment, None outside torchrun."""
    if "WORLD_SIZE" not in os.environ or "RANK" not in os.environ:
        return None
    try:
        world = int(os.environ["WORLD_SIZE"])
        rank = int(os.environ["RANK"])
        local_rank = int(os.environ.get("LOCAL_RANK", rank))
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
    except ValueError as e:
        raise DistributedError(
            f"malformed torchrun environment ({e}): RANK, WORLD_SIZE, LOCAL_RANK are integers"
        ) from e
    if not (0 <= rank < world and 0 <= local_rank < local_world <= world):
        raise DistributedError(
            f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={world}, LOCAL_RANK={local_rank}, "
            f"LOCAL_WORLD_SIZE={local_world}"
        )
    return rank, world, local_rank, local_world


def init_distributed(
    device: str | torch.device = "cpu", backend: str | None = None, timeout_s: float = COLLECTIVE_TIMEOUT_S
) -> DistributedContext:
    """Joins the torchrun job of this process, or returns the single-process context outside torchrun.

    Args:
        device: what the ranks compute on. ``cuda`` gives each rank ``cuda:LOCAL_RANK`` (made the current device, so
            nerfstudio's ``eval_setup`` loads the model there) and needs a GPU per local rank.
        backend: ``nccl`` or ``gloo``; default nccl for CUDA, gloo for CPU. Ignored in a single process.
        timeout_s: how long a collective may wait for the slowest rank.

    Reads RANK, WORLD_SIZE, LOCAL_RANK (and MASTER_ADDR/MASTER_PORT through ``env://``) as torchrun sets them.
    Launch settings that cannot work raise :class:`DistributedError` before any process group is made.
    """
    global _current, _owns_group
    if backend is not None and backend not in BACKENDS:
        raise DistributedError(f"unknown backend {backend!r}; use one of {', '.join(BACKENDS)}")
    env = torchrun_env()
    if env is None or env[1] == 1:
        _current = SINGLE_PROCESS
        return _current
    rank, world, local_rank, local_world = env
    device = torch.device(device)
    if device.type not in ("cpu", "cuda"):
        raise DistributedError(f"device {str(device)!r}: distributed runs compute on 'cpu' or 'cuda'")
    context = DistributedContext(rank, world, local_rank, backend)
    context.device(device)  # refuses an explicit cuda:N
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise DistributedError(
                f"device {str(device)!r} asked for, but CUDA is not available here: use --device cpu"
            )
        if torch.cuda.device_count() < local_world:
            raise DistributedError(
                f"torchrun started {local_world} processes on this host but it has {torch.cuda.device_count()} CUDA "
                f"device(s): use --nproc_per_node {torch.cuda.device_count()} (one rank per GPU)"
            )
        torch.cuda.set_device(local_rank)
    backend = backend or ("nccl" if device.type == "cuda" else "gloo")
    if backend == "nccl" and device.type != "cuda":
        raise DistributedError("backend nccl needs CUDA devices; use --backend gloo for a CPU run")
    import torch.distributed as dist

    if not dist.is_available():
        raise DistributedError("this torch build has no torch.distributed; run a single process")
    if dist.is_initialized():  # made by the caller: join it as it is
        if dist.get_world_size() != world or dist.get_rank() != rank:
            raise DistributedError("an existing process group disagrees with torchrun's RANK/WORLD_SIZE")
        backend = str(dist.get_backend())
    else:
        from datetime import timedelta

        kwargs = {"device_id": torch.device("cuda", local_rank)} if backend == "nccl" else {}
        timeout = timedelta(seconds=timeout_s)
        dist.init_process_group(backend=backend, rank=rank, world_size=world, timeout=timeout, **kwargs)
        _owns_group = True
    _current = DistributedContext(rank, world, local_rank, backend)
    return _current


def shutdown() -> None:
    """Leaves the process group made by :func:`init_distributed` (if any); back to a single process."""
    global _current, _owns_group
    if _owns_group:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
        _owns_group = False
    _current = SINGLE_PROCESS


@contextlib.contextmanager
def distributed_session(device: str | torch.device = "cpu", backend: str | None = None) -> Iterator[DistributedContext]:
    """:func:`init_distributed` for the body, :func:`shutdown` after it (what the CLI subcommands use).

    After a body that ended normally on every rank, the ranks meet at a barrier before leaving the group, so that no
    rank tears its group down while another still uses it (a gloo rank that left first while rank 0 was still
    assembling the file could abort at exit). After an error the ranks leave at once (the others may be gone)."""
    context = init_distributed(device, backend)
    try:
        yield context
    except BaseException:
        shutdown()
        raise
    with contextlib.suppress(Exception):  # a rank that failed on its own has left: nothing to wait for
        context.barrier()
    shutdown()
