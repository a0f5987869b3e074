"""The dataset configs of both environments on one base (benchmark.dataset_config): their
digests, which name every cached dataset folder, are the ones the configs had before they
shared it, for the defaults and for every built-in preset's [dataset] table.

The pinned digests were computed by the code of commit edbea8e, before the shared base; the
smoke ones are also the folder names the storage commit d45204a recorded
(craftworld-758987ae5c7dec78, navigation-20f331420ac56bed). A digest that changes renames
every cached dataset, so these numbers change only with a GENERATOR_VERSION or FORMAT_VERSION
bump.
"""

from __future__ import annotations

import json

import pytest

from benchmark.data.dataset import DatasetConfig
from benchmark.dataset_config import DatasetSettings
from benchmark.environments import get_environment
from benchmark.navigation.data import NavDatasetConfig
from benchmark.suites import builtin_presets, load_preset, load_suite

CRAFT_DIGESTS = {None: "68791f24f3c774a7", "smoke": "758987ae5c7dec78",
                 "cpu": "68791f24f3c774a7", "paper": "68791f24f3c774a7",
                 "prototype": "bac069d99a6f4732"}
NAV_DIGESTS = {None: "2d1419e073520c9f", "smoke": "20f331420ac56bed",
               "cpu": "bc3bc2d96da70b9c", "paper": "2d1419e073520c9f"}


def test_the_pins_cover_every_built_in_preset():
    assert set(CRAFT_DIGESTS) - {None} == set(builtin_presets())
    assert set(NAV_DIGESTS) - {None} == set(load_suite("nav").presets)


@pytest.mark.parametrize("preset", sorted(CRAFT_DIGESTS, key=str))
def test_craftworld_digests_are_unchanged(preset):
    if preset is None:
        config = DatasetConfig()
    else:
        config = get_environment("craftworld").data_config(load_preset(preset).dataset)
    assert config.digest() == CRAFT_DIGESTS[preset]


@pytest.mark.parametrize("preset", sorted(NAV_DIGESTS, key=str))
def test_navigation_digests_are_unchanged(preset):
    if preset is None:
        config = NavDatasetConfig()
    else:
        suite = load_suite("nav")
        chosen = load_preset(preset, suite.presets, "navigation")
        config = get_environment("navigation").data_config(chosen.dataset)
    assert config.digest() == NAV_DIGESTS[preset]


@pytest.mark.parametrize("config_class", [DatasetConfig, NavDatasetConfig])
def test_a_config_survives_its_manifest(config_class):
    """The config a manifest holds (to_dict, written as JSON) reads back as the same config
    with the same digest: the folder a dataset was built in is the folder it is found in."""
    config = config_class(num_samples=300, seed=7)
    assert isinstance(config, DatasetSettings)
    again = config_class.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config and again.digest() == config.digest()
    assert config_class(num_samples=301, seed=7).digest() != config.digest()


def test_the_two_configs_name_different_folders():
    """The environment's version string is part of the digest, so equal fields of the two
    environments never share a folder name."""
    assert DatasetConfig.versions["env"] != NavDatasetConfig.versions["env"]
    assert set(DatasetConfig.versions) == set(NavDatasetConfig.versions) == {
        "format", "generator", "env"}
