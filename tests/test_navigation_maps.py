"""The map_server loader on the seven real maps, quantisation and the procedural generator."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from benchmark import limits
from benchmark.errors import BenchError
from benchmark.navigation.grid import GridSettings, largest_region, quantise
from benchmark.navigation.maps import FREE, OCCUPIED, UNKNOWN, load_map, occupancy_of, read_source
from benchmark.navigation.procedural import procedural_grids, procedural_map

MAPS = Path(__file__).resolve().parents[2] / "shared" / "maps"
if not MAPS.is_dir():
    MAPS = Path("/work/shared/maps")
needs_maps = pytest.mark.skipif(not MAPS.is_dir(), reason=f"real maps folder {MAPS} is absent")

# The README of the map folder: (free, occupied, unknown) fractions under map_server's rules.
README_FRACTIONS = {
    "willow-2010-02-18-0.10": (0.317, 0.002, 0.681),
    "willow-full-0.05": (0.499, 0.012, 0.489),
    "stata_basement": (0.138, 0.008, 0.854),
    "building_31": (0.960, 0.039, 0.001),
    "turtlebot3_world": (0.054, 0.005, 0.941),
    "depot": (0.968, 0.032, 0.000),
    "warehouse": (0.845, 0.018, 0.137),
}
README_SHAPES = {"willow-2010-02-18-0.10": (608, 566), "willow-full-0.05": (945, 1165),
                 "stata_basement": (1300, 1730), "building_31": (648, 693),
                 "turtlebot3_world": (384, 384), "depot": (307, 604), "warehouse": (1674, 1006)}


@needs_maps
def test_the_folder_holds_the_seven_maps() -> None:
    assert sorted(p.stem for p in MAPS.glob("*.yaml")) == sorted(README_FRACTIONS)


@needs_maps
@pytest.mark.parametrize("name", sorted(README_FRACTIONS))
def test_real_map_fractions_match_the_readme(name: str) -> None:
    occupancy = load_map(MAPS / f"{name}.yaml")
    assert occupancy.shape == README_SHAPES[name]
    fractions = occupancy.fractions()
    for key, expected in zip(("free", "occupied", "unknown"), README_FRACTIONS[name],
                             strict=True):
        assert fractions[key] == pytest.approx(expected, abs=0.005), key


@needs_maps
@pytest.mark.parametrize("name", sorted(README_FRACTIONS))
def test_real_maps_quantise_to_one_connected_region(name: str) -> None:
    grid = quantise(load_map(MAPS / f"{name}.yaml"))
    assert grid.free.sum() >= 20
    assert np.array_equal(largest_region(grid.free), grid.free)


@needs_maps
def test_world_and_pixel_coordinates_round_trip_with_yaw() -> None:
    stata = load_map(MAPS / "stata_basement.yaml")  # origin yaw 3.14
    for row, col in ((0, 0), (100, 1500), (1299, 1729)):
        x, y = stata.pixel_to_world(row, col)
        assert stata.world_to_pixel(x, y) == (row, col)
    depot = load_map(MAPS / "depot.yaml")  # origin (0, 0): the bottom-left pixel is at (0, 0)
    assert depot.world_to_pixel(0.01, 0.01) == (depot.shape[0] - 1, 0)


def _write_map(folder: Path, pixels: np.ndarray, yaml_text: str, image: str = "m.pgm") -> Path:
    Image.fromarray(pixels.astype(np.uint8)).save(folder / image)
    path = folder / "m.yaml"
    path.write_text(yaml_text)
    return path


def test_thresholds_negate_and_defaults(tmp_path: Path) -> None:
    pixels = np.array([[0, 254, 205, 100]])
    path = _write_map(tmp_path, pixels, "image: m.pgm\nresolution: 0.1\n")
    classes = load_map(path).classes[0].tolist()
    assert classes == [OCCUPIED, FREE, UNKNOWN, UNKNOWN]  # 100 -> p = 0.61: between
    path = _write_map(tmp_path, pixels, "image: m.pgm\nresolution: 0.1\nnegate: 1\n")
    # negate: 205 -> 50, p = 0.80 (occupied); 100 -> 155, p = 0.39 (between)
    assert load_map(path).classes[0].tolist() == [FREE, OCCUPIED, OCCUPIED, UNKNOWN]


def test_scale_and_raw_modes(tmp_path: Path) -> None:
    pixels = np.array([[0, 254, 128, 255]])
    scale = _write_map(tmp_path, pixels, "image: m.pgm\nresolution: 0.1\nmode: scale\n")
    values = load_map(scale).occupancy[0].tolist()
    assert values[:2] == [100, 0] and 0 < values[2] < 100
    raw = _write_map(tmp_path, np.array([[0, 254, 128, 255]]),
                     "image: m.pgm\nresolution: 0.1\nmode: raw\n")
    loaded = load_map(raw)
    assert loaded.occupancy[0].tolist() == [0, -1, -1, -1]  # raw values above 100: unknown
    assert loaded.classes[0].tolist() == [FREE, UNKNOWN, UNKNOWN, UNKNOWN]


@pytest.mark.parametrize(("text", "message"), [
    ("resolution: 0.05\n", "missing key 'image'"),
    ("image: m.pgm\n", "missing key 'resolution'"),
    ("image: m.pgm\nresolution: -1\n", r"resolution = -1; allowed: a finite number in \(0, "),
    ("image: m.pgm\nresolution: 0.1\nmode: fancy\n",
     "mode = 'fancy'; allowed: one of 'trinary', 'scale', 'raw'"),
    ("- just\n- a list\n", "YAML mapping"),
    ("image: m.pgm\nresolution: 0.1\norigin: [.nan, 0, 0]\n", r"origin\[0\] = nan"),
    ("image: m.pgm\nresolution: 0.1\norigin: [0, 0]\n", "origin has too few items"),
    ("image: m.pgm\nresolution: 0.1\ncolour: red\n", "unknown key 'colour'; allowed: image"),
    ("image: m.pgm\nresolution: .inf\n", "resolution = inf"),
    ("image: m.pgm\nresolution: '0.1'\n", "resolution = '0.1'"),
    ("image: m.pgm\nresolution: 0.1\nnegate: 2\n", "negate = 2"),
    ("image: m.pgm\nresolution: 0.1\nfree_thresh: 0.9\n", "free_thresh"),
    ("image: m.pgm\nresolution: 0.1\norigin: " + "[" * 40 + "]" * 40 + "\n",
     "deeper than 32 levels"),
    ("image: m.pgm\nresolution: 0.1\norigin: " + "[" * 5000 + "]" * 5000 + "\n",
     "deeper than 32 levels"),
])
def test_bad_yaml_is_a_one_line_error(tmp_path: Path, text: str, message: str) -> None:
    path = _write_map(tmp_path, np.zeros((4, 4)), text)
    with pytest.raises(BenchError, match=message) as caught:
        load_map(path)
    assert "\n" not in str(caught.value)


def test_an_image_beyond_the_pixel_limit_is_refused_from_its_header(tmp_path: Path) -> None:
    """A PGM header declaring 100,000 x 100,000 pixels (10 GB as PIL would decode it) is refused
    before a pixel is read; the limit is named."""
    (tmp_path / "big.pgm").write_bytes(b"P5\n100000 100000\n255\n" + bytes(64))
    (tmp_path / "big.yaml").write_text("image: big.pgm\nresolution: 0.05\n")
    with pytest.raises(BenchError, match=r"limit MAX_MAP_PIXELS"):
        load_map(tmp_path / "big.yaml")
    (tmp_path / "wide.pgm").write_bytes(b"P5\n5000 4000\n255\n" + bytes(64))
    (tmp_path / "wide.yaml").write_text("image: wide.pgm\nresolution: 0.05\n")
    with pytest.raises(BenchError, match=r"5000 x 4000 pixels; allowed: at most 16777216"):
        load_map(tmp_path / "wide.yaml")


def test_missing_or_foreign_image(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("image: gone.pgm\nresolution: 0.1\n")
    with pytest.raises(BenchError, match="does not exist"):
        load_map(path)
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "m.jpg")
    path.write_text("image: m.jpg\nresolution: 0.1\n")
    with pytest.raises(BenchError, match="JPEG; allowed: PGM, PNG"):
        load_map(path)
    (tmp_path / "junk.pgm").write_bytes(b"not an image at all")
    path.write_text("image: junk.pgm\nresolution: 0.1\n")
    with pytest.raises(BenchError, match="not a readable PGM or PNG"):
        load_map(path)


@pytest.mark.parametrize("content", [b"P5 garbage", b"P5\n4 x\n255\n" + bytes(16),
                                     b"P5\n4 4\nmax\n" + bytes(16)])
def test_a_bad_pgm_header_is_a_one_line_error(tmp_path: Path, content: bytes) -> None:
    """PIL raises ValueError for a size or maximum that is no number."""
    (tmp_path / "bad.pgm").write_bytes(content)
    path = tmp_path / "m.yaml"
    path.write_text("image: bad.pgm\nresolution: 0.1\n")
    with pytest.raises(BenchError, match=r"bad\.pgm is not a readable PGM or PNG") as caught:
        load_map(path)
    assert "\n" not in str(caught.value)


def test_a_map_without_free_cells_is_refused(tmp_path: Path) -> None:
    path = _write_map(tmp_path, np.full((20, 20), 205), "image: m.pgm\nresolution: 0.1\n")
    with pytest.raises(BenchError, match="no free navigation cell"):
        quantise(load_map(path))


def test_mixed_cell_rule(tmp_path: Path) -> None:
    pixels = np.full((10, 10), 254)
    pixels[0, 0] = 0  # one occupied pixel in the top-left 5 x 5 cell
    pixels[5:7, 5:] = 205  # 10 unknown pixels (40 %) in the bottom-right cell
    pixels[0:1, 5:] = 205  # 5 unknown pixels (20 %) in the top-right cell
    occupancy = load_map(_write_map(tmp_path, pixels, "image: m.pgm\nresolution: 0.1\n"))
    settings = GridSettings(cell_size=0.5, largest_region=False)
    assert quantise(occupancy, settings).free.tolist() == [[False, True], [True, False]]
    lenient = GridSettings(cell_size=0.5, occupied_share=0.05, unknown_share=0.5,
                           largest_region=False)
    assert quantise(occupancy, lenient).free.all()


def test_procedural_maps_are_seeded_and_gmapping_like() -> None:
    first = procedural_map(np.random.default_rng(3), 12.0)
    again = procedural_map(np.random.default_rng(3), 12.0)
    other = procedural_map(np.random.default_rng(4), 12.0)
    assert np.array_equal(first.classes, again.classes)
    assert not np.array_equal(first.classes, other.classes)
    fractions = first.fractions()
    assert fractions["free"] > 0.3 and fractions["occupied"] > 0.01 and fractions["unknown"] > 0
    grids = procedural_grids(0, 8, 24, GridSettings())
    assert grids.shape == (8, 24, 24)
    assert np.array_equal(grids, procedural_grids(0, 8, 24, GridSettings()))
    for free in grids:
        assert free.mean() >= 0.2 and np.array_equal(largest_region(free), free)


def test_a_map_is_read_once_and_decoded_from_what_was_read(tmp_path: Path) -> None:
    """read_source keeps both files' bytes: the map decodes after the files are gone, so what
    was checked is what is used (and what `bench maps import` copies)."""
    Image.fromarray(np.full((3, 5), 254, np.uint8)).save(tmp_path / "m.pgm")
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.5\n")
    image_bytes = (tmp_path / "m.pgm").read_bytes()
    source = read_source(tmp_path / "m.yaml")
    (tmp_path / "m.pgm").unlink()
    (tmp_path / "m.yaml").unlink()
    assert source.image_bytes == image_bytes
    assert source.document == {"image": "m.pgm", "resolution": 0.5}
    occupancy = occupancy_of(source)
    assert occupancy.shape == (3, 5) and occupancy.name == "m"
    assert (occupancy.classes == FREE).all()


def test_an_image_file_beyond_the_byte_limit_is_refused_before_it_is_read(tmp_path: Path) -> None:
    """A small image with data appended after its pixels: refused from the file's size."""
    image = tmp_path / "m.pgm"
    image.write_bytes(b"P5\n4 4\n255\n" + bytes(16))
    os.truncate(image, limits.MAX_MAP_IMAGE_BYTES + 1)  # sparse: nothing is written
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.5\n")
    with pytest.raises(BenchError, match=r"m\.pgm holds 134217729 bytes; allowed: at most "
                                         r"134217728 \(limit MAX_MAP_IMAGE_BYTES\)"):
        load_map(tmp_path / "m.yaml")


@pytest.mark.parametrize(("image_name", "form", "copied"), [
    ("pic.yaml", "PPM", "m.pgm"),   # an image named like the map's YAML overwrote it
    ("pic.PNG", "PNG", "m.png"), ("pic", "PPM", "m.pgm"), ("pic.pgm", "PNG", "m.png"),
])
def test_an_imported_image_is_named_by_what_it_is(tmp_path: Path, image_name: str, form: str,
                                                  copied: str) -> None:
    from benchmark.navigation.cli import import_map

    Image.fromarray(np.full((6, 6), 254, np.uint8)).save(tmp_path / image_name, format=form)
    (tmp_path / "m.yaml").write_text(f"image: {image_name}\nresolution: 0.5\n")
    import_map(tmp_path / "m.yaml", tmp_path / "set")
    assert sorted(p.name for p in (tmp_path / "set").iterdir()) == sorted(
        [copied, "m.yaml", "m.preview.png"])
    assert load_map(tmp_path / "set" / "m.yaml").shape == (6, 6)
