"""Exponential moving average of a model's weights (`optim.ema_decay`), for evaluation and checkpoints.

After every optimiser step, each floating-point tensor of the state (parameters and BatchNorm running
statistics) moves towards the live one: ema = decay * ema + (1 - decay) * live; integer buffers (BatchNorm's
batch counter) are copied. The copy starts equal to the live model.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn


class WeightEma:
    """An EMA copy of `model` (a deep copy in eval mode, never trained directly)."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0 < decay < 1:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.updates = 0

    def _pairs(self, live: nn.Module) -> tuple[list[torch.Tensor], list[torch.Tensor], list[tuple]]:
        mine, theirs = self.model.state_dict(), live.state_dict()
        floats = [k for k, v in mine.items() if v.is_floating_point()]
        others = [(mine[k], theirs[k]) for k in mine if not mine[k].is_floating_point()]
        return [mine[k] for k in floats], [theirs[k].detach() for k in floats], others

    @torch.no_grad()
    def update(self, live: nn.Module) -> None:
        """One EMA step towards `live` (the unwrapped model being trained); batched over all tensors."""
        ema, current, others = self._pairs(live)
        torch._foreach_lerp_(ema, current, 1.0 - self.decay)
        for mine, theirs in others:
            mine.copy_(theirs)
        self.updates += 1

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "updates": self.updates, "model": self.model.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["decay"] != self.decay:
            raise ValueError(f"EMA state has decay {state['decay']}, the run uses {self.decay}")
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])
