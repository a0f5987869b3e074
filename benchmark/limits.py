"""The largest inputs the harness accepts, named in one place.

``benchmark.schema`` refers to each of these, so every file and table is checked against them
before anything is allocated or written, and each refusal names its limit. They sit far above
every built-in preset (the paper preset: 470,000 steps of 256 on 50,000 samples; its datasets
hold 50,000 samples and 2,000 maps); what they stop is a typo or a hostile file that would ask
for terabytes of memory or years of compute.
"""

from __future__ import annotations

MAX_DATASET_SAMPLES = 10_000_000
"""training samples of a dataset, and samples of an analysis or accuracy estimate (200 x the
paper's 50,000; a CraftWorld sample keeps six demonstrations, about 2 kB, so 20 GB)"""
MAX_TEST_REFERENCES = 10_000
"""test references per skill of a CraftWorld dataset (the paper: 20)"""
MAX_MAPS = 1_000_000
"""procedural maps of a navigation dataset (the paper's scale: 2,000)"""
MAX_GRID_CELLS = 512
"""cells per side of a navigation world (the observation is that many pixels a side)"""
MAX_CELL_METRES = 100.0
"""metres per navigation cell (the built-in presets: 0.5; a whole building in one cell beyond)"""
MAX_DATASET_BYTES_PER_SAMPLE = 1024 * 1024
"""uncompressed bytes one stated sample (or test reference) may take in a dataset's archives:
built datasets take about 1 KB (50 MB for 50,000 CraftWorld samples); checked from the zip
directory before anything is decompressed (an archive of 2.9 MB declared 3 GB of zeros)"""
MAX_JOURNAL_LINE = 4 * 1024 * 1024
"""bytes of one line of an Optuna journal: Optuna writes one operation a line, well under 1 MB;
a journal of one 1 GB line was read whole (2.4 GB) before its refusal"""
MAX_WORLD_METRES = 1e6
"""|x| and |y| of a pose or goal given to `bench maps plan`, in metres: a map of 4096 pixels a
side at MAX_CELL_METRES is 409.6 km across; 1e308 overflowed the cell arithmetic"""
MAX_OBSERVATION_CHANNELS = 64
"""channels of the observation a checkpoint names (CraftWorld's frames have at most 9, a
navigation window 3; its sides are at most MAX_GRID_CELLS): the agent is built before its
weights are read, and a shape of 3 x 20,000 x 20,000 allocated 9.6 GB before any refusal"""
MAX_SEED = 2**63 - 1
"""seeds: numpy, torch and the hashed split all take 64-bit seeds"""

MAX_TRAIN_STEPS = 10_000_000
"""optimiser steps of a run, and of an analysis's probes and decoders (21 x the paper's
470,000: a step costs milliseconds at best, so beyond this a run would take weeks)"""
MAX_BATCH_SIZE = 16_384
"""samples per batch (64 x the paper's 256): a CraftWorld image batch of this size is about
1.2 GB of frames as float32 (six 33 x 30 x 3 frames a sample), more still with activations"""
MAX_NETWORK_WIDTH = 8_192
"""an agent's hidden, embedding and latent widths and decoder channels (32 x the paper's 256):
a dense layer of this width on an equally wide input holds 67 M weights, 0.8 GB with Adam's
two moments; twice the width is four times that"""
MAX_POLICY_HIDDEN_LAYERS = 16
"""hidden layers of an agent's policy MLP (4 x the paper's SKILL, 4): a plain ReLU stack without
residual paths or normalisation; each layer adds a width-squared block of weights"""
MAX_LEARNING_RATE = 10.0
"""a learning rate above this diverges at once with Adam (the built-in agents use 1e-3)"""
MAX_LOSS_WEIGHT = 1e6
"""a loss weight or margin (the built-in agents use 1e-4 .. 1); beyond it float32 losses lose
the other terms entirely"""

MAX_EPISODES = 100_000
"""evaluation episodes of one protocol (the paper's largest protocol runs 320): every episode
of a protocol steps in one batch, each holding its world and frames"""
MAX_EPISODES_TOTAL = 500_000
"""evaluation episodes of a suite's protocols together, per unit"""
MAX_EPISODES_SCALE = 100.0
"""the factor on the reference's episode counts ([eval] episodes_scale; 320 x 100 = 32,000)"""
MAX_EPISODE_STEPS = 100_000
"""an episode's step cap (the reference's longest: 550 steps for 16 skills)"""

MAX_MAP_PIXELS = 4096 * 4096
"""pixels of a map_server image (a 4096-pixel side at 5 cm is a 200 m building): decoded as
float64 RGBA it takes 0.5 GB, and its header is read before any pixel is"""
MAX_MAP_IMAGE_BYTES = 128 * 1024 * 1024
"""bytes of a map_server image file: twice the largest honest one (MAX_MAP_PIXELS as 8-bit
RGBA, stored uncompressed), so that data appended after the pixels is refused before the
file is read, copied or decoded"""
MAX_NESTING_DEPTH = 32
"""how deeply tables and lists may nest in a TOML, YAML or JSON file (the deepest the harness
writes or reads is 4); a deeper file is refused, never a RecursionError"""
MAX_TEXT_FILE_BYTES = 4 * 1024 * 1024
"""bytes of a text file a user hands in (a suite file, a map YAML; the built-in suites are
under 2 kB): read whole and parsed, so its size bounds the memory before a byte is parsed"""
MAX_BOOTSTRAP_REPS = 100_000
"""bootstrap resamples of a report's intervals (the default: 2,000); each resample redraws
every seed and episode of every cell"""
MAX_TRIALS = 100_000
"""trials of one `bench study` invocation (--n-trials); each is a unit of minutes or more"""

MAX_RETRIES = 100
"""times an engine may retry a failed unit (the default: 3)"""
MAX_PARALLEL_TASKS = 100_000
"""engine tasks (Slurm array jobs, Ray tasks) at once: above any cluster's partition"""
MAX_TASK_MINUTES = 43_200
"""the time limit of one engine task, minutes (30 days; Slurm's own default is often 1 hour)"""
