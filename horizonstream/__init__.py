"""horizonstream: the HorizonStream streaming 3D reconstruction model.

Built from the ops of `horizonstream_kernels` (no fla / flash-attn / xformers):

- `HorizonStreamConfig`, `get_preset` — presets "release", "paper", "tiny";
- `HorizonStream` — the network; `from_preset(name)`, `from_checkpoint(path)` (strict);
- `preprocess` — any RGB frames → model input (long edge 518, centre crop to multiples of 14);
- `StreamSession` — bounded-state streaming: `push`, `flush`, `reset`, `state_bytes`;
- `training_step`, `horizonstream_losses` — the paper's losses and one optimiser step.
"""
from .config import HorizonStreamConfig, PRESETS, get_preset
from .model import CheckpointMismatchError, ChunkOutput, HorizonStream, chunk_schedule
from .preprocess import preprocess, preprocessed_size
from .session import PoseConsensus, StreamOutput, StreamSession
from .train import LossWeights, TrainingTargets, horizonstream_losses, training_step

__all__ = [
    "HorizonStreamConfig", "PRESETS", "get_preset",
    "HorizonStream", "ChunkOutput", "CheckpointMismatchError", "chunk_schedule",
    "preprocess", "preprocessed_size",
    "StreamSession", "StreamOutput", "PoseConsensus",
    "TrainingTargets", "LossWeights", "horizonstream_losses", "training_step",
]
