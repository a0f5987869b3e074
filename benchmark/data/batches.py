"""Training batches: sampled from a dataset as packed states, rendered on the training device.

Sample construction follows the reference (spec 7): with probability 0.5 the reference and the
demonstration swap roles; the current frame t is drawn uniformly among the frames that carry an
expert action; the label is the expert action at t.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from benchmark.craftworld import render
from benchmark.craftworld.core import PACKED_SIZE
from benchmark.craftworld.env import observation_space
from benchmark.craftworld.rules import GRID_SIZE, NUM_CELLS, NUM_TYPES
from benchmark.data.dataset import CraftDataset
from benchmark.data.generate import ROLES
from benchmark.data.replay import replay_final, replay_frames
from benchmark.sampling import MODES, SplitSampler, draw_modes, label_times

FRAME_KEYS = ("ref_start", "ref_end", "start", "current", "end")
# Reconstruction targets of the gated VAEs (SKILL): a frame pair for each branch, taken from the
# sample itself (mode 0), its skill partner (mode 1) or its knowledge partner (mode 2); the
# mode is drawn separately for the reference branch ("ref_mode") and the current one ("mode").
# "ref_current" is the reference's frame at the same share of its length as t (for L_C).
PARTNER_KEYS = ("ref_target_start", "ref_target_end", "target_start", "target_current",
                "ref_current")
# The demonstration's skill and knowledge partners' (first, last) frames: what SKILL's partner
# similarity loss and partner distances read.
PARTNER_PAIR_KEYS = ("skill_start", "skill_end", "knowledge_start", "knowledge_end")
# The episode the current branch acts in when a sample's mode picks it (SKILL's training_modes
# "acting", the paper's Figure 3): the demonstration (mode 0), its skill partner (1) or its
# knowledge partner (2), with its frames at its own time t and its expert's action there.
ACTING_KEYS = ("acting_start", "acting_current", "acting_end")
MODE_SUFFIXES = ("", "_skill", "_knowledge")


def observation_shape(observation: str) -> tuple[int, int, int]:
    """Channels-first shape of what networks see; an unknown observation is one line."""
    height, width, channels = observation_space(observation).shape  # it refuses the unknown
    return channels, height, width


class TorchRenderer:
    """Packed states (N, 103) uint8 -> observations (N, C, H, W) float32 in [0, 1], on a device.

    The same patch table as the numpy renderer, so both give identical pictures."""

    def __init__(self, observation: str, device: torch.device | str = "cpu") -> None:
        observation_space(observation)  # an unknown name is refused, not drawn as symbolic
        self.observation = observation
        self.device = torch.device(device)
        self.patches = torch.as_tensor(render.PATCHES, device=self.device)
        self.cells = torch.arange(NUM_CELLS, device=self.device)

    def __call__(self, packed: np.ndarray | torch.Tensor) -> torch.Tensor:
        packed = torch.as_tensor(packed, device=self.device).reshape(-1, PACKED_SIZE).long()
        grid = packed[:, :NUM_CELLS]
        agent = packed[:, NUM_CELLS]
        holding = packed[:, NUM_CELLS + 1]
        hunger = packed[:, NUM_CELLS + 2]
        if self.observation == "image":
            return self._images(grid, agent, holding, hunger)
        return self._symbolic(grid, agent, holding, hunger)

    def _images(self, grid, agent, holding, hunger) -> torch.Tensor:
        count = grid.shape[0]
        agent_here = (self.cells[None, :] == agent[:, None]).long()
        held = holding[:, None] * agent_here
        patches = self.patches[grid, agent_here, held]  # (N, 100, 3, 3, 3)
        top = patches.reshape(count, GRID_SIZE, GRID_SIZE, 3, 3, 3).permute(0, 1, 3, 2, 4, 5)
        top = top.reshape(count, 3 * GRID_SIZE, 3 * GRID_SIZE, 3)
        status = torch.zeros(count, 3, 3 * GRID_SIZE, 3, dtype=torch.uint8, device=self.device)
        status[:, :, 0:3, 0] = hunger.to(torch.uint8)[:, None, None]
        status[:, :, 3:6, :] = ((holding > 0).to(torch.uint8) * 255)[:, None, None, None]
        image = torch.cat([top, status], dim=1)
        return image.permute(0, 3, 1, 2).float().div_(255.0)

    def _symbolic(self, grid, agent, holding, hunger) -> torch.Tensor:
        count = grid.shape[0]
        planes = torch.nn.functional.one_hot(grid, NUM_TYPES + 1).float()
        planes[..., 0] = 0.0  # plane 0 is the agent, not "empty"
        rows = torch.arange(count, device=self.device)
        planes[rows, agent, 0] = 1.0
        holders = rows[holding > 0]
        planes[holders, agent[holders], holding[holders]] = 1.0
        top = planes.reshape(count, GRID_SIZE, GRID_SIZE, NUM_TYPES + 1)
        status = torch.zeros(count, 1, GRID_SIZE, NUM_TYPES + 1, device=self.device)
        status[:, 0, 0, 0] = (hunger > 127).float()
        status[holders, 0, 1, 0] = 1.0
        status[holders, 0, 2, holding[holders]] = 1.0
        return torch.cat([top, status], dim=1).permute(0, 3, 1, 2).contiguous()


class BatchSampler(SplitSampler):
    """CraftWorld's training batches: packed states of the split's episodes, rendered on the
    device as ``observation``."""

    def __init__(self, dataset: CraftDataset, split: str, observation: str,
                 device: torch.device | str = "cpu", partners: bool = False) -> None:
        super().__init__(dataset, split, partners)
        self.render = TorchRenderer(observation, device)
        self.skip_last = int(dataset.config.expert_style == "reference")
        # Both sides can be the demonstration (the role swap), so both keep every frame; the
        # partners' frames are only replayed for agents that reconstruct them.
        roles = ROLES if partners else ("current", "reference")
        self.frames = {role: replay_frames(dataset.roles[role]) for role in roles}
        self.actions = {role: (dataset.roles[role].actions, dataset.roles[role].offsets)
                        for role in roles}
        self.frame_keys = FRAME_KEYS + (
            PARTNER_KEYS + PARTNER_PAIR_KEYS + ACTING_KEYS if partners else ())

    def packed_batch(self, rng: np.random.Generator, size: int) -> dict[str, np.ndarray]:
        samples = self.draw_samples(rng, size)
        swap = rng.random(size) < 0.5
        out = {key: np.empty((size, PACKED_SIZE), np.uint8) for key in self.frame_keys}
        out["action"] = np.empty(size, np.int64)
        if self.partners:
            out["acting_action"] = np.empty(size, np.int64)
        out["sample"], out["swapped"] = samples, swap  # which episodes (for tests)
        draws = rng.random(size)
        modes = draw_modes(rng, size) if self.partners else None
        for demo_role, ref_role, rows in (("current", "reference", ~swap),
                                          ("reference", "current", swap)):
            picked = samples[rows]
            frames, offsets = self.frames[demo_role]
            ref_frames, ref_offsets = self.frames[ref_role]
            actions, action_offsets = self.actions[demo_role]
            lengths = offsets[picked + 1] - offsets[picked] - 1
            t = self._label_times(lengths, draws[rows])
            out["start"][rows] = frames[offsets[picked]]
            out["current"][rows] = frames[offsets[picked] + t]
            out["end"][rows] = frames[offsets[picked + 1] - 1]
            out["ref_start"][rows] = ref_frames[ref_offsets[picked]]
            out["ref_end"][rows] = ref_frames[ref_offsets[picked + 1] - 1]
            out["action"][rows] = actions[action_offsets[picked] + t]
            if self.partners:
                share = t / lengths
                ref_t = np.rint(share * (ref_offsets[picked + 1] - 1 - ref_offsets[picked]))
                out["ref_current"][rows] = ref_frames[ref_offsets[picked] + ref_t.astype(int)]
                self._targets(out, rows, picked, demo_role, share, modes[1][rows], "target")
                self._targets(out, rows, picked, ref_role, share, modes[0][rows], "ref_target")
                self._partner_pairs(out, rows, picked, demo_role)
                self._acting(out, rows, picked, demo_role, draws[rows], modes[1][rows])
        if self.partners:
            out["ref_mode"], out["mode"] = modes
            # what the reference shares with the demonstration: the skill list, in another
            # world (a skill pair: SKILL gates the losses that read the two by it)
            out["policy_pair"] = np.full(size, MODES.index("skill"), np.int64)
        return out

    def _label_times(self, lengths: np.ndarray, draws: np.ndarray) -> np.ndarray:
        """The reference expert draws t from 0..len-3 of its frames (exit frame included):
        every action but the last one, its expert's random closing move. The clean expert makes
        no such move, so there every action is a label."""
        return label_times(lengths, draws, self.skip_last)

    def _partner_pairs(self, out: dict[str, np.ndarray], rows: np.ndarray, picked: np.ndarray,
                       demo_role: str) -> None:
        """The (first, last) frames of the demonstration's skill and knowledge partners."""
        for kind in ("skill", "knowledge"):
            frames, offsets = self.frames[f"{demo_role}_{kind}"]
            out[f"{kind}_start"][rows] = frames[offsets[picked]]
            out[f"{kind}_end"][rows] = frames[offsets[picked + 1] - 1]

    def _acting(self, out: dict[str, np.ndarray], rows: np.ndarray, picked: np.ndarray,
                demo_role: str, draws: np.ndarray, modes: np.ndarray) -> None:
        """ACTING_KEYS and "acting_action": the episode each sample's current-branch mode picks,
        at the time the sample's draw gives in that episode's own length (mode 0: the
        demonstration's own t, frame and label)."""
        for chosen, where, samples, role in _by_mode(rows, picked, modes, demo_role):
            frames, offsets = self.frames[role]
            actions, action_offsets = self.actions[role]
            t = self._label_times(offsets[samples + 1] - offsets[samples] - 1, draws[chosen])
            out["acting_start"][where] = frames[offsets[samples]]
            out["acting_current"][where] = frames[offsets[samples] + t]
            out["acting_end"][where] = frames[offsets[samples + 1] - 1]
            out["acting_action"][where] = actions[action_offsets[samples] + t]

    def _targets(self, out: dict[str, np.ndarray], rows: np.ndarray, picked: np.ndarray,
                 role: str, share: np.ndarray, modes: np.ndarray, prefix: str) -> None:
        """One branch's reconstruction targets. The current branch (prefix "target") wants
        (first frame, frame t): a partner's frame at the same share of its own length stands in
        for t (partners differ in length). The reference branch wants (first, last)."""
        for chosen, where, samples, mode_role in _by_mode(rows, picked, modes, role):
            frames, offsets = self.frames[mode_role]
            first, last = offsets[samples], offsets[samples + 1] - 1
            out[f"{prefix}_start"][where] = frames[first]
            if prefix == "ref_target":
                out["ref_target_end"][where] = frames[last]
            else:  # mode 0 reads its own demonstration, where share * length is t again
                current = first + np.rint(share[chosen] * (last - first)).astype(np.int64)
                out["target_current"][where] = frames[current]

    def batch(self, rng: np.random.Generator, size: int) -> dict[str, torch.Tensor]:
        packed = self.packed_batch(rng, size)
        keys = self.frame_keys
        images = self.render(np.concatenate([packed[key] for key in keys])).split(size)
        batch = dict(zip(keys, images, strict=True))
        labels = ("action", "mode", "ref_mode", "acting_action", "policy_pair") if (
            self.partners) else ("action",)
        for key in labels:
            if key in packed:
                batch[key] = torch.as_tensor(packed[key], device=self.render.device)
        return batch


__all__ = ["ACTING_KEYS", "FRAME_KEYS", "MODES", "PARTNER_KEYS", "PARTNER_PAIR_KEYS",
           "BatchSampler", "TorchRenderer", "observation_shape", "replay_final"]


def _by_mode(rows: np.ndarray, picked: np.ndarray, modes: np.ndarray, role: str
             ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """Per mode present in ``modes``: (its mask over the rows, the batch rows, the samples
    picked for them, the episode role it reads: ``role`` or one of its partners)."""
    row_ids = np.nonzero(rows)[0]
    for mode, suffix in enumerate(MODE_SUFFIXES):
        chosen = modes == mode
        if chosen.any():
            yield chosen, row_ids[chosen], picked[chosen], role + suffix
