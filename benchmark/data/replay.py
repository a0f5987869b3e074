"""Frames of stored demonstrations, by replaying their actions through the batched core."""

from __future__ import annotations

import numpy as np

from benchmark.craftworld.core import PACKED_SIZE, CraftWorldBatch, unpack_states
from benchmark.data.generate import DemoBlock


def _padded_actions(block: DemoBlock) -> np.ndarray:
    lengths = block.lengths()
    width = int(lengths.max()) if len(lengths) else 0
    padded = np.full((len(lengths), width), -1, dtype=np.int16)
    steps = np.arange(width)
    mask = steps[None, :] < lengths[:, None]
    padded[mask] = block.actions
    return padded


def replay_frames(block: DemoBlock) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of every demonstration: (frames (F, 103) uint8, offsets (M + 1,)).

    Demonstration m's frames are ``frames[offsets[m]:offsets[m + 1]]`` (its actions + 1)."""
    lengths = block.lengths()
    offsets = np.concatenate([[0], np.cumsum(lengths + 1)]).astype(np.int64)
    frames = np.empty((int(offsets[-1]), PACKED_SIZE), dtype=np.uint8)
    world = CraftWorldBatch(len(lengths), keep_images=False)
    world.load(unpack_states(block.initial))
    actions = _padded_actions(block)
    frames[offsets[:-1]] = block.initial
    for step in range(actions.shape[1]):
        world.step(actions[:, step])
        live = np.nonzero(lengths > step)[0]
        packed = world.pack()
        frames[offsets[live] + step + 1] = packed[live]
    return frames, offsets


def replay_final(block: DemoBlock) -> np.ndarray:
    """The last frame of every demonstration (M, 103), without keeping the others."""
    world = CraftWorldBatch(len(block.initial), keep_images=False)
    world.load(unpack_states(block.initial))
    for step_actions in _padded_actions(block).T:
        world.step(step_actions)
    return world.pack()
