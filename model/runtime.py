"""Where the work runs: the device a setting names, and the process group `torchrun` starts.

Training and the index build run as one process, or as several under torchrun (which sets WORLD_SIZE, RANK
and LOCAL_RANK); inference picks its device through the same `resolve_device`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.distributed as dist


def resolve_device(setting: str | torch.device = "auto") -> torch.device:
    """ "auto": cuda when a GPU is visible, else cpu; anything else as torch spells it (cpu, cuda:1 ...)."""
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(setting)


def yield_to_the_model(worker_id: int) -> None:
    """A DataLoader worker at the lowest priority. On the CPU the workers share the cores with the model's
    threads: at nice 19 they fill its idle moments instead of preempting its parallel regions, where every
    thread waits for the slowest (with the NHWC conv stem, a stage-3 step 1.1-1.2x faster on 2 cores,
    docs/benchmarks.md).
    What the workers produce is unchanged."""
    os.nice(19)


def worker_init_for(device: torch.device) -> Callable[[int], None] | None:
    """The `worker_init_fn` of a DataLoader feeding a model on `device`: the workers yield on the CPU; on a
    GPU they are what keeps it fed."""
    return yield_to_the_model if device.type == "cpu" else None


@dataclass(frozen=True)
class Processes:
    """This process's place among the torchrun processes (rank 0 of 1 when run alone) and its device."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        """Wait until every process gets here (nothing to wait for when alone)."""
        if self.distributed:
            dist.barrier()


def start_processes(device_setting: str) -> Processes:
    """Join the torchrun process group when WORLD_SIZE > 1 (nccl on CUDA, gloo on CPU); pick the device."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_setting)
    if device.type == "cuda":
        device = torch.device("cuda", local_rank if world_size > 1 else (device.index or 0))
        torch.cuda.set_device(device)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Processes(rank, world_size, device)


def stop_processes() -> None:
    """Leave the process group, if this process is in one."""
    if dist.is_initialized():
        dist.destroy_process_group()
