"""What every environment's dataset config shares (CraftWorld's ``DatasetConfig``, navigation's
``NavDatasetConfig``): the checks of a settings dataclass (``schema.Settings``: its table's
bounds, whether read from a preset, a manifest or built in code) and the digest that names its
cache folder.

The digest is the config's table and the versions that decide what it generates (``versions``:
the data format, the generator, the environment), as JSON with sorted keys, hashed: a change to
any of them names another folder, so an old cache is never read as a new one. Its form is part
of every cached dataset's name (``tests/test_dataset_config.py`` pins the built-in presets').
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any, ClassVar

from benchmark import schema


class DatasetSettings(schema.Settings):
    """A frozen dataclass that decides a dataset's content."""

    versions: ClassVar[Mapping[str, Any]] = {}
    """what besides the config decides the content: {"format": ..., "generator": ...,
    "env": ...} (the manifest and the generator's versions, the environment's)"""

    def digest(self) -> str:
        """16 hex digits naming the dataset's cache folder."""
        canonical = json.dumps({**self.versions, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]
