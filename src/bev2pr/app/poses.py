"""``poses.csv``, the pose table of a folder of images (``bev2pr place build --images``, ``bev2pr eval``): its one
reader, and latitude/longitude → UTM metres.

The file: comma-separated UTF-8 text (a BOM is fine; UTF-16 with a BOM is read too), a header, then one image
a line. Columns:

* ``image`` — the image's path relative to the folder (required), one line per image: paths are normalised
  (``./a.jpg`` and ``sub/../a.jpg`` are ``a.jpg``), so one file cannot be listed twice in two spellings;
* its position — ``x,y`` in metres of any one planar frame (a local ENU frame, UTM, a SLAM map), **or**
  ``lat,lon`` in degrees (WGS84), which :func:`to_metres` projects to UTM; never both;
* ``heading_deg`` — optional: the view direction in degrees in the frame of ``x, y`` (counter-clockwise from the
  x axis; with ``lat,lon``, from east), empty where unknown;
* ``camera`` — optional: a ``camera.json`` (path relative to the folder) for that image, where one folder holds
  several rigs;
* any other column (``token``, ``scene``, ``sequence``, ``condition``, ``timestamp`` …) is kept as text, for the
  command that asks for it (``bev2pr eval --exclude-same-sequence COLUMN --subsets COLUMN``).
"""
from __future__ import annotations

import codecs
import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from bev2pr.errors import Bev2prError

POSES_CSV = "poses.csv"
#: The form of ``poses.csv``, for messages.
POSES_FORM = ("header image,x,y (metres) or image,lat,lon (degrees), optional heading_deg, camera and any other "
              "column (token, scene, sequence, condition …), one image a line")
#: How to save a ``poses.csv`` that cannot be read, for messages.
SAVE_AS_UTF8 = "save it as UTF-8 CSV (Excel: Save As → 'CSV UTF-8 (Comma delimited)')"
#: What counts as an image file of a folder (``every_image``).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
METRES, DEGREES = "metres", "degrees"
#: Beyond this many degrees of longitude from the zone's central meridian, one UTM zone distorts distances (and the
#: series loses accuracy); such folders are far apart for place recognition anyway.
MAX_ZONE_SPREAD_DEG = 9.0


class PosesError(Bev2prError):
    """A ``poses.csv`` (or its folder) that cannot be read as the module doc says; the message names the file, the
    line and the field."""


@dataclass
class PoseTable:
    """The ``poses.csv`` of one folder, as columns (one row per image, in file order).

    Attributes:
        folder: the folder. image: ``(N,)`` paths relative to it, normalised (``os.path.normpath``).
        position: ``(N, 2)`` float64: ``x, y`` metres (``units == "metres"``) or ``lat, lon`` degrees
            (``units == "degrees"``).
        heading_deg: ``(N,)`` float64, NaN where unknown.
        columns: every other column, as stripped text (``camera`` included).
    """

    folder: Path
    image: list[str]
    position: np.ndarray
    heading_deg: np.ndarray
    units: str
    columns: dict[str, list[str]]
    #: Where the positions come from: ``"poses.csv"`` here; ``"vpr-datasets-downloader"`` (the file names) for a
    #: :class:`bev2pr.app.vpr_names.NamedPoseTable`.
    format: ClassVar[str] = POSES_CSV

    def __len__(self) -> int:
        return len(self.image)

    @property
    def path(self) -> Path:
        """The ``poses.csv`` file."""
        return self.folder / POSES_CSV

    def where(self, i: int) -> str:
        """Row ``i`` in a message: ``…/poses.csv line 5 (a.jpg)``."""
        return f"{self.path} line {i + 2} ({self.image[i]})"

    def column(self, name: str, what: str) -> list[str]:
        """The text column ``name``; :class:`PosesError` naming the columns there are when it is absent."""
        if name not in self.columns:
            have = ", ".join(["image", *(("x", "y") if self.units == METRES else ("lat", "lon")), *self.columns])
            raise PosesError(f"{self.path} has no column {name!r} ({what}); its columns: {have}")
        return self.columns[name]


def finite_number(text: str, where: str, name: str, expected: str) -> float:
    """``text`` as a finite float; else :class:`PosesError` ``"{where}: {name} is '…', expected {expected}"``."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise PosesError(f"{where}: {name} is {text!r}, expected {expected}")
    return v


def _separator_hint(header: list[str]) -> str:
    """`` (it is separated by ';' …)`` when a one-column header holds another separator, else empty."""
    if len(header) == 1:
        for sep, name in ((";", "';'"), ("\t", "tabs"), ("|", "'|'")):
            if sep in header[0] and "image" in (h.strip() for h in header[0].split(sep)):
                return (f" (its header {header[0]!r} is separated by {name}; {POSES_CSV} is comma-separated: "
                        f"{SAVE_AS_UTF8})")
    return ""


def poses_text(path: Path) -> str:
    """The text of a ``poses.csv``: UTF-8 (its BOM dropped) or UTF-16 with a BOM (Excel's "Unicode text", Windows
    PowerShell's ``>``: the BOM says which, so nothing is guessed).

    Raises:
        PosesError: a ZIP file (an Excel workbook), NUL bytes (UTF-16 without a BOM, or binary), or bytes that are
            not UTF-8 (Latin-1 / Windows-1252, as Excel's plain "CSV" saves accents), with the line."""
    data = path.read_bytes()
    if data.startswith(b"PK\x03\x04"):
        raise PosesError(f"{path} is a ZIP archive (an Excel workbook .xlsx?), not CSV text; {SAVE_AS_UTF8}")
    utf16 = data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE))
    if not utf16 and b"\0" in data:
        line = data.count(b"\n", 0, data.index(b"\0")) + 1
        raise PosesError(f"{path} holds NUL bytes (line {line}), which CSV text never does: UTF-16 without a "
                         f"byte-order mark, or not a text file; {SAVE_AS_UTF8}")
    try:
        text = data.decode("utf-16" if utf16 else "utf-8-sig")
    except UnicodeDecodeError as err:
        if utf16:
            raise PosesError(f"{path} starts with a UTF-16 byte-order mark but is not UTF-16 text ({err.reason} at "
                             f"byte {err.start}); {SAVE_AS_UTF8}") from None
        line = data.count(b"\n", 0, err.start) + 1
        raise PosesError(f"{path} is not UTF-8 text: line {line} holds the byte 0x{data[err.start]:02x}, which "
                         f"UTF-8 does not allow there (Latin-1 or Windows-1252, as Excel's plain 'CSV (Comma "
                         f"delimited)' saves accents?); {SAVE_AS_UTF8}") from None
    return text


def read_poses(folder: str | os.PathLike, what: str = "image folder", every_image: bool = False) -> PoseTable:
    """Read ``folder/poses.csv`` (module doc).

    Args:
        folder: the folder of images. what: how messages name it (``--queries``).
        every_image: also refuse image files of the folder (:data:`IMAGE_SUFFIXES`, not in subfolders) that
            ``poses.csv`` does not list: an evaluation over a folder should not silently skip part of it.

    Raises:
        PosesError: a missing folder or file, a file that is not text (:func:`poses_text`), an empty file or
            table, a missing or mixed column (a file separated by ``;`` or tabs is named so), a bad number, a
            latitude or longitude out of range, a missing image, an image listed twice (paths are compared
            normalised: ``./a.jpg`` is ``a.jpg``), an unlisted image (``every_image``) — with the line.
    """
    folder = Path(folder)
    path = folder / POSES_CSV
    if not folder.is_dir():
        raise PosesError(f"{what} {folder} is not a folder (a folder of images with {POSES_CSV}: {POSES_FORM})")
    if not path.is_file():
        empty = not any(folder.iterdir())
        raise PosesError(f"{what} {folder} {'is empty' if empty else f'holds no {POSES_CSV}'}; it needs images and "
                         f"a {POSES_CSV}: {POSES_FORM}")
    text = poses_text(path)
    if not text.strip():
        raise PosesError(f"{path} is empty{' (0 bytes)' if not path.stat().st_size else ''}; it needs a {POSES_FORM}")
    reader = csv.DictReader(io.StringIO(text, newline=""))
    rows = []
    try:
        for row in reader:
            rows.append(row)
    except csv.Error as err:  # a quote never closed runs one field to the end, past csv's field size limit
        raise PosesError(f"{path}: line {len(rows) + 2}: {err} (a '\"' never closed?); {POSES_FORM}") from None
    header = [h.strip() for h in (reader.fieldnames or [])]
    rows = [{(k or "").strip(): (v or "").strip() if isinstance(v, str) else "" for k, v in r.items()} for r in rows]
    metres, degrees = {"x", "y"} & set(header), {"lat", "lon"} & set(header)
    if "image" not in header:
        raise PosesError(f"{path} lacks the column image{_separator_hint(header)}; {POSES_FORM}")
    if metres and degrees:
        raise PosesError(f"{path} has both x,y (metres) and lat,lon (degrees) columns: mixed units; keep one pair")
    pair = ("x", "y") if metres or not degrees else ("lat", "lon")
    missing = [c for c in pair if c not in header]
    if missing:
        raise PosesError(f"{path} lacks the column(s) {', '.join(missing)}; {POSES_FORM}")
    if not rows:
        raise PosesError(f"{path} lists no image; {POSES_FORM}")
    units = METRES if pair == ("x", "y") else DEGREES
    expected = "a finite number (metres)" if units == METRES else None
    position = np.zeros((len(rows), 2))
    heading = np.full(len(rows), np.nan)
    images: list[str] = []
    seen: dict[str, tuple[int, str]] = {}
    for i, rec in enumerate(rows):
        line = i + 2
        given = rec.get("image", "")
        if not given or not (folder / given).is_file():
            raise PosesError(f"{path}: line {line}: image {given!r} is not a file under {folder}")
        image = os.path.normpath(given)  # ./a.jpg and sub/../a.jpg are a.jpg: one image, one line
        if image in seen:
            first, spelt = seen[image]
            same = "" if spelt == given else f" (as {spelt!r}: the same file)"
            raise PosesError(f"{path}: line {line} repeats the image {given!r} of line {first}{same}; give each "
                             f"image one line")
        seen[image] = line, given
        images.append(image)
        if units == METRES:
            position[i] = [finite_number(rec.get(c, ""), f"{path}: line {line}", c, expected) for c in pair]
        else:
            at = f"{path}: line {line}"
            lat = finite_number(rec.get("lat", ""), at, "lat", "a latitude in degrees, −80 to 84 (UTM)")
            lon = finite_number(rec.get("lon", ""), at, "lon", "a longitude in degrees, −180 to 180")
            if not -80.0 <= lat <= 84.0:
                raise PosesError(f"{path}: line {line}: lat is {lat:g}, out of range: a latitude lies in −90…90 "
                                 f"degrees, and UTM covers −80…84 (nearer the poles give x,y in metres)")
            if not -180.0 <= lon <= 180.0:
                raise PosesError(f"{path}: line {line}: lon is {lon:g}, out of range: a longitude lies in "
                                 f"−180…180 degrees")
            position[i] = lat, lon
        text = rec.get("heading_deg", "")
        if text:
            heading[i] = finite_number(text, f"{path}: line {line}", "heading_deg", "degrees, or empty where unknown")
    if every_image:
        listed = set(images)
        unlisted = sorted(p.name for p in folder.iterdir()
                          if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and p.name not in listed)
        if unlisted:
            raise PosesError(f"{len(unlisted)} image(s) of {folder} have no line in {path} (e.g. {unlisted[0]}): "
                             f"give each its pose, or move it out of the folder")
    known = {"image", "x", "y", "lat", "lon", "heading_deg"}
    columns = {h: [r.get(h, "") for r in rows] for h in header if h and h not in known}
    return PoseTable(folder, images, position, heading, units, columns)


def check_units(tables: list[PoseTable]) -> str:
    """The units all ``tables`` share; :class:`PosesError` when one is in metres and another in degrees (the two
    cannot be compared)."""
    units = {t.units for t in tables}
    if len(units) > 1:
        by = {u: next(t for t in tables if t.units == u).path for u in units}
        raise PosesError(f"mixed units: {by[METRES]} gives x,y in metres but {by[DEGREES]} gives lat,lon in degrees; "
                         f"give both folders in one of the two")
    return units.pop()


def utm_zone(lat: np.ndarray, lon: np.ndarray) -> int:
    """The UTM zone number of the median position (its 6° band, with the Norway and Svalbard exceptions)."""
    import utm

    return int(utm.latlon_to_zone_number(float(np.median(lat)), float(np.median(lon))))


def to_metres(tables: list[PoseTable]) -> tuple[list[np.ndarray], dict]:
    """``(N, 2)`` ``x, y`` metres of each table, all in one frame, and a record of that frame.

    Metres are kept as they are (``{"frame": "as given"}``). Latitude/longitude go to UTM easting/northing in the
    zone of the median position of all tables (one zone for all, even where a few images lie over its edge), with
    the northern false northing for all, so the frame is continuous across the equator:
    ``{"frame": "UTM", "zone": 32, "hemisphere": "N"}``. Headings stay as given: relative to east for lat/lon.

    Raises:
        PosesError: mixed units (:func:`check_units`), or positions over :data:`MAX_ZONE_SPREAD_DEG` of longitude
            from the zone's central meridian.
    """
    units = check_units(tables)
    if units == METRES:
        return [t.position.copy() for t in tables], {"frame": "as given", "units": METRES}
    import utm

    lat = np.concatenate([t.position[:, 0] for t in tables])
    lon = np.concatenate([t.position[:, 1] for t in tables])
    zone = utm_zone(lat, lon)
    central = utm.zone_number_to_central_longitude(zone)
    spread = [np.abs((t.position[:, 1] - central + 180.0) % 360.0 - 180.0).max() for t in tables]
    if max(spread) > MAX_ZONE_SPREAD_DEG:
        far = tables[int(np.argmax(spread))]
        raise PosesError(f"the images span more than {MAX_ZONE_SPREAD_DEG:g}° of longitude from UTM zone {zone}'s "
                         f"central meridian ({central}°; e.g. in {far.path}): one planar frame would distort "
                         f"distances; evaluate each region apart, or give x,y in metres")
    out = []
    for t in tables:
        e, n, _, _ = utm.from_latlon(t.position[:, 0], t.position[:, 1], force_zone_number=zone,
                                     force_northern=True)
        out.append(np.stack([np.asarray(e, np.float64), np.asarray(n, np.float64)], axis=1))
    return out, {"frame": "UTM", "units": DEGREES, "zone": zone, "hemisphere": "N", "central_meridian_deg": central}
