"""model/runtime.py: the one device rule and the torchrun process start-up (multi-process runs are covered
by the two-process build and training tests)."""

from __future__ import annotations

import os

import pytest
import torch

from model.evaluate import describe_dataset
from model.runtime import resolve_device, start_processes, stop_processes, worker_init_for, yield_to_the_model


def test_auto_is_cuda_only_when_a_gpu_is_visible(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")


def test_named_devices_are_taken_as_torch_spells_them():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    with pytest.raises(RuntimeError):
        resolve_device("tpu-please")


def test_alone_is_rank_0_of_1_with_no_process_group(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    processes = start_processes("cpu")
    assert (processes.rank, processes.world_size, processes.device) == (0, 1, torch.device("cpu"))
    assert processes.is_main and not processes.distributed
    processes.barrier()  # nothing to wait for
    assert not torch.distributed.is_initialized()
    stop_processes()  # a no-op outside a process group


class WorkerNiceness(torch.utils.data.Dataset):
    """Images of zeros labelled with the niceness of the process that loaded them."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, index: int) -> tuple[torch.Tensor, int]:
        return torch.zeros(3, 8, 8), os.nice(0)


class Flat(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.ones(1))

    def describe(self, images: torch.Tensor, flip: bool = True) -> torch.Tensor:
        return images.flatten(1)[:, :4] * self.weight


def test_loader_workers_yield_to_a_model_on_the_cpu_only():
    assert worker_init_for(torch.device("cpu")) is yield_to_the_model
    assert worker_init_for(torch.device("cuda", 0)) is None  # there they are what keeps the GPU fed
    # the evaluation's loader, end to end: the items come from workers at nice 19
    _, niceness = describe_dataset(Flat(), WorkerNiceness(), batch_size=2, workers=1)
    assert niceness.tolist() == [19] * 4
