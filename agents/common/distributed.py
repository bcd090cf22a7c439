"""Training across processes with ``torch.distributed``: ranks, shards and collectives.

An agent's `learn` run under an initialised process group (``torchrun``, or
``torch.distributed.init_process_group`` by the caller) trains one model on all ranks:
``batch_size`` stays the global batch, each rank builds and trains on its own contiguous
shard of every batch (rows ``rank * B / W`` to ``(rank + 1) * B / W`` of the batch a single
process would draw), and DistributedDataParallel averages the gradients. The flows' coupling
(OT, COT) is solved per rank on the local shard, so COT under W ranks pairs within batches
of ``B / W`` rows; the independent coupling and Diffusion Policy give the single-process
weights (up to float rounding of the gradient average).
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

#: ``(rank, world_size)`` of this process's part of every training batch.
Shard = tuple[int, int]


def active() -> bool:
    """Whether this process is one rank of an initialised process group."""
    return dist.is_available() and dist.is_initialized()


def rank_and_world() -> Shard:
    """``(rank, world_size)``: ``(0, 1)`` outside a process group."""
    if not active():
        return 0, 1
    return dist.get_rank(), dist.get_world_size()


def is_main_process() -> bool:
    """True on rank 0 (and outside a process group): the rank that saves, logs, evaluates."""
    return rank_and_world()[0] == 0


def shard_rows(batch_size: int, shard: Shard) -> slice:
    """The rows of a ``batch_size`` batch that rank ``shard[0]`` of ``shard[1]`` trains on.

    Raises:
        ValueError: Unless ``batch_size`` splits evenly over the ranks.
    """
    rank, world = shard
    if batch_size % world:
        raise ValueError(
            f"batch_size {batch_size} does not split evenly over {world} ranks: the "
            f"global batch must be a multiple of the world size"
        )
    size = batch_size // world
    return slice(rank * size, (rank + 1) * size)


def init_from_environment() -> bool:
    """Join the process group ``torchrun`` describes in the environment, if there is one.

    Gloo on the CPU, NCCL when CUDA is present (each rank then on ``cuda:LOCAL_RANK``).
    Returns whether a process group is active afterwards.
    """
    if active():
        return True
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if torch.cuda.is_available():
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl")
    else:
        dist.init_process_group("gloo")
    return True


def barrier() -> None:
    """Wait for every rank (a no-op outside a process group)."""
    if active():
        dist.barrier()


def mean_over_ranks(value: torch.Tensor) -> torch.Tensor:
    """``value`` averaged over the ranks (itself outside a process group)."""
    if not active():
        return value
    total = value.detach().clone()
    dist.all_reduce(total)
    return total / dist.get_world_size()


def decision_of_rank_zero(flag: bool, device: torch.device) -> bool:
    """Rank 0's ``flag`` on every rank, so that all stop (or go on) together."""
    if not active():
        return flag
    # NCCL moves only CUDA tensors; gloo only CPU ones.
    tensor = torch.tensor([int(flag)], device=device if device.type == "cuda" else "cpu")
    dist.broadcast(tensor, src=0)
    return bool(tensor.item())
