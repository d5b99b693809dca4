"""model/runtime.py: the one device rule and the torchrun process start-up (multi-process runs are covered
by the two-process build and training tests)."""

from __future__ import annotations

import pytest
import torch

from model.runtime import resolve_device, start_processes, stop_processes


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
