"""horizonstream: the HorizonStream streaming 3D reconstruction model.

Built from the ops of `horizonstream_kernels` (no fla / flash-attn / xformers):

- `HorizonStreamConfig`, `get_preset` — presets "release", "paper", "tiny";
- `HorizonStream` — the network; `from_preset(name)`, `from_checkpoint(path)` (strict);
- `StreamSession` — bounded-state streaming: `push`, `flush`, `reset`, `state_bytes`;
- `training_step`, `horizonstream_losses` — the paper's losses and one optimiser step.
"""
from .config import HorizonStreamConfig, PRESETS, get_preset
from .model import CheckpointMismatchError, ChunkOutput, HorizonStream, chunk_schedule
from .session import PoseConsensus, StreamOutput, StreamSession
from .train import LossWeights, TrainingTargets, horizonstream_losses, training_step

__all__ = [
    "HorizonStreamConfig", "PRESETS", "get_preset",
    "HorizonStream", "ChunkOutput", "CheckpointMismatchError", "chunk_schedule",
    "StreamSession", "StreamOutput", "PoseConsensus",
    "TrainingTargets", "LossWeights", "horizonstream_losses", "training_step",
]
