"""What `asa-index build` is asked to do. Kept free of heavy imports: the command line reads its option
defaults and help texts from these fields."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

PARTITION_SIZE = 1024  # records per saved partition (a multiple of any sensible batch size)
VIEWS = ("satellite", "drone")


def _cli(help_text: str, **argparse_keywords: object) -> dict[str, object]:
    """Field metadata: what `asa-index build --help` says about the option."""
    return {"help": help_text, **argparse_keywords}


@dataclass(frozen=True)
class BuildOptions:
    """How a gallery is indexed. `asa-index build` takes its defaults and help texts from these fields."""

    view: str = field(
        metadata=_cli(
            "which branch the gallery is: satellite tiles (/localize) or drone images (/navigate)",
            choices=VIEWS,
        )
    )
    # a FAISS factory string, or "auto" (chosen by size and memory_budget)
    factory: str = field(default="Flat", metadata=_cli("FAISS factory string, e.g. IVF1024,Flat or HNSW32"))
    memory_budget: int = field(default=4 * 2**30, metadata=_cli("for --auto: index memory budget"))
    batch_size: int = field(default=32, metadata=_cli("images per forward pass (divides --partition-size)"))
    workers: int = field(default=2, metadata=_cli("DataLoader worker processes"))
    partition_size: int = field(
        default=PARTITION_SIZE, metadata=_cli("items per saved partition (the unit a resumed build skips)")
    )
    # reuse this index's trained (empty) quantizer: shards that merge
    trained_from: Path | None = field(
        default=None, metadata=_cli("reuse this index's trained quantizer (for merging)")
    )
    # training sample for IVF / PQ (None: faiss_index.training_size)
    train_size: int | None = field(
        default=None,
        metadata=_cli("gallery vectors to train IVF / PQ on (default: 256 per IVF list, at least 10000)"),
    )
