"""ROS map_server maps: a YAML file next to a PGM or PNG image -> free / occupied / unknown cells.

The rules are map_server's (ROS 1 ``map_server`` and Nav2 ``map_io``): a pixel's grey level v
(colour channels averaged; ``v -> 255 - v`` when ``negate``) gives the occupancy probability
p = (255 - v) / 255. In ``trinary`` mode a pixel is occupied when p > ``occupied_thresh``, free when
p < ``free_thresh`` and unknown otherwise; ``scale`` mode keeps the probability in between (and
makes transparent pixels unknown); ``raw`` mode takes the grey level as the occupancy value.
Array row 0 is the image's top row (largest y); ``origin`` is the world pose of the bottom-left
pixel.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmark import limits, schema
from benchmark.errors import BenchError

FREE, OCCUPIED, UNKNOWN = 0, 1, 2
CLASS_NAMES = ("free", "occupied", "unknown")
MODES = schema.MAP_MODES
IMAGE_FORMATS = {"PNG": "PNG", "PPM": "PGM"}  # Pillow's format name -> what users call it
# map_server's two-argument form (`map_server image.pgm resolution`) defaults are schema.MapYaml's.


@dataclass(frozen=True)
class OccupancyMap:
    """One map: a class per pixel plus the geometry to go between metres and pixels."""

    name: str
    classes: np.ndarray
    """(H, W) uint8: FREE, OCCUPIED or UNKNOWN"""
    occupancy: np.ndarray
    """(H, W) int8: the OccupancyGrid values map_server would publish (0..100, -1 unknown)"""
    resolution: float
    """metres per pixel"""
    origin: tuple[float, float, float]
    """(x, y, yaw) of the bottom-left pixel in the world"""
    source: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return self.classes.shape  # type: ignore[return-value]

    def fractions(self) -> dict[str, float]:
        counts = np.bincount(self.classes.ravel(), minlength=3) / self.classes.size
        return {name: float(counts[i]) for i, name in enumerate(CLASS_NAMES)}

    def world_to_pixel(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the pixel holding world point (x, y); may lie outside the image."""
        ox, oy, yaw = self.origin
        # The origin yaw turns the map in the world; many ROS consumers ignore it, we do not.
        dx, dy = x - ox, y - oy
        mx = math.cos(yaw) * dx + math.sin(yaw) * dy
        my = -math.sin(yaw) * dx + math.cos(yaw) * dy
        col = math.floor(mx / self.resolution)
        row = self.shape[0] - 1 - math.floor(my / self.resolution)
        return row, col

    def pixel_to_world(self, row: float, col: float) -> tuple[float, float]:
        """World (x, y) of a pixel's centre (fractional rows and columns allowed)."""
        ox, oy, yaw = self.origin
        mx = (col + 0.5) * self.resolution
        my = (self.shape[0] - 1 - row + 0.5) * self.resolution
        return (ox + math.cos(yaw) * mx - math.sin(yaw) * my,
                oy + math.sin(yaw) * mx + math.cos(yaw) * my)


@dataclass(frozen=True)
class MapSource:
    """A map's two files as read once, checked, and kept: what was checked is what is decoded
    and what `bench maps import` copies (a second read could find the files changed)."""

    yaml_path: Path
    document: dict[str, Any]
    """the YAML mapping as written (its values checked against schema.MapYaml)"""
    settings: dict[str, Any]
    """the same with map_server's defaults filled in and ``image`` resolved to a path"""
    image_bytes: bytes


def read_source(path: str | Path) -> MapSource:
    """Read a map's YAML and its image once, each refused beyond its size limit."""
    path = Path(path)
    document = _read_yaml_document(path)
    settings = _settings(path, schema.validated(schema.MapYaml, document, f"map file {path}"))
    return MapSource(path, document, settings, _read_image_bytes(settings["image"]))


def _read_yaml_document(path: Path) -> Any:
    import yaml

    schema.check_readable_file(path, "map file")
    try:
        data = yaml.safe_load(schema.read_text(path, f"map file {path}"))
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise BenchError(f"map file {path} is not valid YAML ({_first_line(error)})") from None
    except RecursionError:  # PyYAML composes nested collections recursively
        raise BenchError(f"map file {path} nests deeper than {limits.MAX_NESTING_DEPTH} "
                         "levels (limit MAX_NESTING_DEPTH)") from None
    schema.check_nesting(data, f"map file {path}")
    return data


def _settings(path: Path, values: Any) -> dict[str, Any]:
    image = Path(values.image)
    return {"image": image if image.is_absolute() else path.parent / image,
            "resolution": values.resolution, "origin": values.origin,
            "negate": bool(values.negate), "free_thresh": values.free_thresh,
            "occupied_thresh": values.occupied_thresh, "mode": values.mode}


def _read_image_bytes(path: Path) -> bytes:
    schema.check_readable_file(path, "map image")
    return schema.read_bytes(path, f"map image {path}", limits.MAX_MAP_IMAGE_BYTES,
                             "MAX_MAP_IMAGE_BYTES")


def decode_image(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(grey levels (H, W) float64 with colour channels averaged, alpha (H, W) or None) of the
    bytes of the image file ``path`` (named in errors)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as image:  # the header only: the size comes first
            if image.format not in IMAGE_FORMATS:
                raise BenchError(f"map image {path} is {image.format or 'unknown'}; allowed: "
                                 "PGM, PNG")
            width, height = image.size
            if width * height > limits.MAX_MAP_PIXELS:
                raise BenchError(f"map image {path} is {width} x {height} pixels; allowed: at "
                                 f"most {limits.MAX_MAP_PIXELS} pixels (limit MAX_MAP_PIXELS)")
            image.load()
            return _grey_and_alpha(image)
    except BenchError:
        raise
    # PIL's ValueError: a PGM header whose size or maximum is no number.
    except Image.DecompressionBombError:  # PIL's own bound, far above ours, from its header
        raise BenchError(f"map image {path} is larger than {limits.MAX_MAP_PIXELS} pixels "
                         "(limit MAX_MAP_PIXELS)") from None
    except UnidentifiedImageError:  # its text names the in-memory buffer, not the file
        raise BenchError(f"map image {path} is not a readable PGM or PNG (not an image "
                         "Pillow knows)") from None
    except (OSError, SyntaxError, ValueError) as error:
        raise BenchError(f"map image {path} is not a readable PGM or PNG "
                         f"({_first_line(error)})") from None


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_suffix(data: bytes) -> str:
    """The suffix that names a decodable map image by what it is: .png or .pgm."""
    return ".png" if data.startswith(PNG_SIGNATURE) else ".pgm"


def _grey_and_alpha(image) -> tuple[np.ndarray, np.ndarray | None]:
    if image.mode in ("I;16", "I;16B", "I"):  # 16-bit PGM: scale to map_server's 0..255
        pixels = np.asarray(image, dtype=np.float64)
        top = 65535.0 if pixels.max() > 255 else 255.0
        return pixels * (255.0 / top), None
    if image.mode == "P":
        image = image.convert("RGBA" if "transparency" in image.info else "RGB")
    has_alpha = image.mode in ("LA", "RGBA", "PA")
    pixels = np.asarray(image.convert("RGBA" if has_alpha else "RGB"), dtype=np.float64)
    grey = pixels[..., :3].mean(axis=2)
    return grey, (pixels[..., 3] if has_alpha else None)


def classify(grey: np.ndarray, alpha: np.ndarray | None, settings: dict[str, Any]
             ) -> tuple[np.ndarray, np.ndarray]:
    """(classes, OccupancyGrid values) of an image under the YAML's settings."""
    free_thresh, occupied_thresh = settings["free_thresh"], settings["occupied_thresh"]
    if settings["mode"] == "raw":
        values = np.rint(grey).astype(np.int16)
        # Raw values are occupancy percentages; 255 is int8 -1, the unknown value.
        unknown = values > 100
        share = values / 100.0
        classes = np.where(share > occupied_thresh, OCCUPIED,
                           np.where(share < free_thresh, FREE, UNKNOWN))
        classes[unknown] = UNKNOWN
        return classes.astype(np.uint8), np.where(unknown, -1, values).astype(np.int8)
    level = 255.0 - grey if settings["negate"] else grey
    probability = (255.0 - level) / 255.0
    occupied = probability > occupied_thresh
    free = probability < free_thresh
    classes = np.full(grey.shape, UNKNOWN, dtype=np.uint8)
    classes[occupied], classes[free] = OCCUPIED, FREE
    values = np.full(grey.shape, -1, dtype=np.int8)
    values[occupied], values[free] = 100, 0
    if settings["mode"] == "scale":
        between = ~(occupied | free)
        span = max(occupied_thresh - free_thresh, 1e-9)
        scaled = np.rint(99.0 * (probability - free_thresh) / span).astype(np.int8)
        values[between] = scaled[between]
        if alpha is not None:  # scale mode: a transparent pixel is unknown
            transparent = alpha < 255
            values[transparent] = -1
            classes[transparent] = UNKNOWN
    return classes, values


def load_map(path: str | Path) -> OccupancyMap:
    """Load a map_server map from its YAML file."""
    return occupancy_of(read_source(path))


def occupancy_of(source: MapSource) -> OccupancyMap:
    """The map that ``source``'s files describe."""
    settings = source.settings
    grey, alpha = decode_image(source.image_bytes, settings["image"])
    classes, values = classify(grey, alpha, settings)
    return OccupancyMap(name=source.yaml_path.stem, classes=classes, occupancy=values,
                        resolution=settings["resolution"], origin=settings["origin"],
                        source=str(source.yaml_path))


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0][:160] if text else type(error).__name__


__all__ = ["CLASS_NAMES", "FREE", "OCCUPIED", "UNKNOWN", "MapSource", "OccupancyMap",
           "classify", "decode_image", "load_map", "occupancy_of", "read_source"]
