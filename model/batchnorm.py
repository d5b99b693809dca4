"""BatchNorm statistics re-estimated for a model's current weights ("precise BN").

BatchNorm's running statistics are a momentum average over the last few training batches, taken with the
weights of those steps. Two kinds of saved weights need better ones:
- an EMA of the weights (`optim.ema_decay`) has no statistics of its own: averaging the live running
  statistics (or copying them) pairs its weights with another network's statistics, and new layers keep
  most of their initial variance of 1 for thousands of steps (0.999^3000 = 0.05). When the inputs of a BN
  layer vary little between images, as the heads' do with the conv stem (a variance of ~1e-5), either
  turns the descriptor into one shared direction and collapses the retrieval;
- the live weights' own statistics average only ~10 batches (momentum 0.1).
`recalibrate_batchnorm` resets them and takes the exact average over a fixed set of training batches of
each view (each view separately, as training forwards them), with only the BN layers in training mode:
no dropout, no drop-path, no gradients.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch
from torch import Tensor, nn
from torch.nn.modules.batchnorm import _BatchNorm
from torch.utils.data import DataLoader

from model.data import TrainSample, University1652Train
from model.network import ASANet
from model.runtime import worker_init_for


def batchnorm_layers(model: nn.Module) -> list[_BatchNorm]:
    return [m for m in model.modules() if isinstance(m, _BatchNorm)]


@torch.no_grad()
def recalibrate_batchnorm(model: ASANet, batches: Iterable[Tensor]) -> int:
    """Replace every BN layer's running statistics by their average over `batches` (image tensors
    [B, 3, S, S], each forwarded alone); returns the number of batches. The model's mode is restored."""
    layers = batchnorm_layers(model)
    was_training, momenta = model.training, [m.momentum for m in layers]
    model.eval()
    for layer in layers:
        layer.reset_running_stats()
        layer.momentum = None  # None: a cumulative (equal-weight) average over the batches
        layer.train()
    count = 0
    try:
        for images in batches:
            model.head_features(images)
            count += 1
    finally:
        for layer, momentum in zip(layers, momenta, strict=True):
            layer.momentum = momentum
        model.train(was_training)
    if count == 0 and layers:
        raise ValueError("no batches to estimate BatchNorm statistics on")
    return count


def recalibration_seed(run_seed: int, epoch: int) -> int:
    """The seed of the batches the statistics saved after `epoch` completed epochs are estimated on."""
    return run_seed * 10_007 + epoch


def training_batches(
    dataset: University1652Train,
    batches: int,
    batch_size: int,
    seed: int,
    workers: int = 0,
    device: torch.device | str = "cpu",
) -> Iterator[Tensor]:
    """The satellite and the drone images of `batches x batch_size` training pairs drawn (places and
    augmentations) from `seed`, one view's batch at a time: the same images on every call and on every
    process, and no draw from the global RNG (a resumed run stays identical)."""
    generator = torch.Generator().manual_seed(seed)
    places = torch.randint(dataset.num_classes, (batches * batch_size,), generator=generator).tolist()
    keys = [TrainSample(place, seed * 1_000_003 + i) for i, place in enumerate(places)]
    # its own generator: a loader without one draws its workers' base seed from the global RNG
    loader = DataLoader(
        dataset, batch_size=batch_size, sampler=keys, num_workers=workers, generator=generator,
        worker_init_fn=worker_init_for(torch.device(device)),  # `device`: where the model runs
    )  # fmt: skip
    for satellite, drone, _ in loader:
        yield satellite
        yield drone
