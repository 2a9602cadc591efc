"""Folders of VPR-datasets-downloader, the common format of public VPR test sets (Pitts30k, Tokyo 24/7, MSLS, SF-XL,
St Lucia, Nordland …, as VPR-methods-evaluation reads them): each image's position is in its file name, and a dataset
root holds ``images/<split>/database`` and ``images/<split>/queries``.

A name is 14 fields between ``@`` signs, then the extension (:data:`NAME_FORM`)::

    @0584347.71@4477443.34@17@T@040.44453@-079.95474@pano123@05@090@@@@20130801@night@.jpg

Only ``UTM_east`` and ``UTM_north`` (metres) are required; any other field may be empty, and a name may stop
after any field (the last part is the extension). ``UTM_zone_number`` and ``UTM_zone_letter`` come both or neither
(Nordland leaves both empty: its positions are a made-up line, not UTM). ``heading`` is a compass heading: degrees
clockwise from north (0 north, 90 east), as Google Street View gives it. The downloader copies it from its sources
(``download_san_francisco.py`` takes the database's heading from the San Francisco Landmark file names, which are
Street View's, and turns the queries' pose quaternions into the same 0–360 convention) and writes it as
``int(heading):03d``; most sets (Pitts30k, Tokyo 24/7, MSLS, St Lucia, Nordland) leave it empty. This module turns
it into ``poses.csv``'s convention, counter-clockwise from the x axis (east): ``heading_deg = 90 − heading``.

:func:`read_folder` is the one reader of an image folder: its ``poses.csv`` when it has one (that wins over the
names, with a :class:`PoseSourceWarning`), else its file names (:func:`read_named_folder`). Both give a
:class:`~bev2pr.app.poses.PoseTable`; ``table.format`` says which was read.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from bev2pr.app.poses import (
    IMAGE_SUFFIXES,
    METRES,
    POSES_CSV,
    POSES_FORM,
    PosesError,
    PoseTable,
    finite_number,
    read_poses,
    to_metres,
)

#: ``PoseTable.format`` of a folder read from its file names.
DOWNLOADER = "vpr-datasets-downloader"
#: The fields of a name, in order (the downloader's README).
FIELDS = ("UTM_east", "UTM_north", "UTM_zone_number", "UTM_zone_letter", "latitude", "longitude", "pano_id",
          "tile_num", "heading", "pitch", "roll", "height", "timestamp", "note")
NAME_FORM = "@" + "@".join(FIELDS) + "@.jpg"
#: UTM latitude bands (no I, no O); N and after are the northern hemisphere.
ZONE_LETTERS = "CDEFGHJKLMNPQRSTUVWX"
#: The layout of a dataset root (``bev2pr eval --dataset``).
DATASET_LAYOUT = "ROOT/images/<split>/database and ROOT/images/<split>/queries"
#: The columns a :class:`NamedPoseTable` keeps besides the position and heading (the format's other fields;
#: ``timestamp``, text such as ``20130801_1230``, becomes ``datetime``).
COLUMNS = ("utm_zone", "latitude", "longitude", "pano_id", "tile_num", "pitch", "roll", "height", "datetime", "note")


class PoseSourceWarning(UserWarning):
    """A folder holds both a ``poses.csv`` and VPR-datasets-downloader file names: ``poses.csv`` is read."""


@dataclass(frozen=True)
class VPRName:
    """The fields of one VPR-datasets-downloader file name (module doc).

    Attributes:
        utm_east, utm_north: metres. zone_number: 1–60, or ``None``. zone_letter: the latitude band, or ``None``.
        latitude, longitude, heading, pitch, roll, height: numbers, ``None`` where empty; ``heading`` as written (a
            compass heading, clockwise from north). pano_id, tile_num, timestamp, note: text, ``""`` where empty.
    """

    utm_east: float
    utm_north: float
    zone_number: int | None = None
    zone_letter: str | None = None
    latitude: float | None = None
    longitude: float | None = None
    pano_id: str = ""
    tile_num: str = ""
    heading: float | None = None
    pitch: float | None = None
    roll: float | None = None
    height: float | None = None
    timestamp: str = ""
    note: str = ""

    @property
    def zone(self) -> str:
        """``"17T"``, or ``""`` without a zone."""
        return "" if self.zone_number is None else f"{self.zone_number}{self.zone_letter}"

    @property
    def hemisphere(self) -> str | None:
        """``"N"`` or ``"S"`` (of the zone letter), ``None`` without a zone."""
        return None if self.zone_letter is None else ("N" if self.zone_letter >= "N" else "S")

    @property
    def heading_deg(self) -> float:
        """The heading in ``poses.csv``'s convention: degrees counter-clockwise from east, in [−180, 180); NaN
        where the name has none."""
        return math.nan if self.heading is None else compass_to_heading_deg(self.heading)


def compass_to_heading_deg(compass: float | np.ndarray) -> float | np.ndarray:
    """A compass heading (clockwise from north) as ``poses.csv``'s ``heading_deg`` (counter-clockwise from east),
    in [−180, 180)."""
    return (90.0 - compass + 180.0) % 360.0 - 180.0


def _number(text: str, where: str, field: str, expected: str) -> float:
    return finite_number(text, where, field, f"{expected} ({NAME_FORM})")


def parse_name(name: str, where: str | os.PathLike | None = None) -> VPRName:
    """The fields of the file name ``name`` (a base name; module doc); messages name ``where`` (default ``name``).

    Raises:
        PosesError: a name that does not start with ``@``, more than 14 fields, an empty or non-numeric
            ``UTM_east`` / ``UTM_north``, a zone number out of 1–60, a zone letter that is no latitude band, a zone
            number without a letter (or the other way round), a non-numeric latitude, longitude, heading, pitch,
            roll or height.
    """
    where = str(where if where is not None else name)
    parts = name.split("@")
    if len(parts) < 2 or parts[0]:
        raise PosesError(f"{where}: the name does not start with @, so it holds no position; a "
                         f"VPR-datasets-downloader name is {NAME_FORM}")
    fields = parts[1:-1]
    if len(fields) > len(FIELDS):
        raise PosesError(f"{where}: the name has {len(fields)} fields between @ signs; the format has "
                         f"{len(FIELDS)}: {NAME_FORM}")
    fields += [""] * (len(FIELDS) - len(fields))
    f = dict(zip(FIELDS, (v.strip() for v in fields)))
    for req in ("UTM_east", "UTM_north"):
        if not f[req]:
            raise PosesError(f"{where}: {req} is empty; a VPR-datasets-downloader name needs UTM_east and "
                             f"UTM_north in metres ({NAME_FORM})")
    east = _number(f["UTM_east"], where, "UTM_east", "a number of metres")
    north = _number(f["UTM_north"], where, "UTM_north", "a number of metres")
    number, letter = f["UTM_zone_number"], f["UTM_zone_letter"].upper()
    if bool(number) != bool(letter):
        have, lack = ("UTM_zone_number", "UTM_zone_letter") if number else ("UTM_zone_letter", "UTM_zone_number")
        raise PosesError(f"{where}: {have} is {f[have]!r} but {lack} is empty; give both (e.g. 17@T) or neither")
    zone_number = None
    if number:
        try:
            zone_number = int(number)
        except ValueError:
            zone_number = 0
        if not 1 <= zone_number <= 60:
            raise PosesError(f"{where}: UTM_zone_number is {number!r}, expected a UTM zone, 1 to 60")
        if len(letter) != 1 or letter not in ZONE_LETTERS:
            raise PosesError(f"{where}: UTM_zone_letter is {f['UTM_zone_letter']!r}, expected a latitude band, "
                             f"one of {ZONE_LETTERS}")

    def optional(field: str, expected: str) -> float | None:
        return _number(f[field], where, field, expected) if f[field] else None

    return VPRName(east, north, zone_number, letter or None, optional("latitude", "degrees"),
                   optional("longitude", "degrees"), f["pano_id"], f["tile_num"],
                   optional("heading", "degrees clockwise from north, or empty"), optional("pitch", "degrees"),
                   optional("roll", "degrees"), optional("height", "a number"), f["timestamp"], f["note"])


@dataclass
class NamedPoseTable(PoseTable):
    """A folder read from its VPR-datasets-downloader file names: ``position`` is ``UTM_east, UTM_north`` (metres),
    ``heading_deg`` counter-clockwise from east (NaN where the name has none), ``columns`` the other fields
    (:data:`COLUMNS`).

    Attributes:
        zone: the UTM zone number all its names give, ``None`` where they give none.
        hemisphere: ``"N"`` or ``"S"`` (from the zone letters), ``None`` without a zone.
        zone_letters: the latitude bands its names give (one zone may span several).
    """

    zone: int | None = None
    hemisphere: str | None = None
    zone_letters: tuple[str, ...] = ()
    format: ClassVar[str] = DOWNLOADER

    @property
    def path(self) -> Path:
        """The folder (its file names are the table)."""
        return self.folder

    def where(self, i: int) -> str:
        """Row ``i`` in a message: its file."""
        return str(self.folder / self.image[i])


def _frame(zone: int | None, hemisphere: str | None, letters: tuple[str, ...]) -> dict:
    read = {"units": METRES, "read_from": "VPR-datasets-downloader file names (UTM_east, UTM_north)"}
    if zone is None:
        return {"frame": "UTM_east, UTM_north as in the file names (no zone given)", "zone": None,
                "hemisphere": None, "name": "UTM east/north of the file names, no zone", **read}
    name = f"UTM zone {zone}{letters[0]}" if len(letters) == 1 else \
        f"UTM zone {zone} ({', '.join(f'{zone}{v}' for v in letters)})"
    return {"frame": "UTM", "zone": zone, "hemisphere": hemisphere, "zone_letter": "".join(letters), "name": name,
            **read}


def _zone_text(zone: int | None, hemisphere: str | None) -> str:
    if zone is None:
        return "no zone"
    return f"zone {zone} ({'northern' if hemisphere == 'N' else 'southern'} hemisphere)"


def folder_images(folder: str | os.PathLike) -> list[str]:
    """The image files under ``folder`` (:data:`~bev2pr.app.poses.IMAGE_SUFFIXES`, subfolders too, as
    VPR-methods-evaluation globs them), as sorted paths relative to it."""
    folder = Path(folder)
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def read_named_folder(folder: str | os.PathLike, what: str = "image folder",
                      images: list[str] | None = None) -> NamedPoseTable:
    """Read every image of ``folder`` (:func:`folder_images`, or ``images``) from its VPR-datasets-downloader name.

    Raises:
        PosesError: a folder without images, a name that is not one (:func:`parse_name`; the message names the
            file), or names of two UTM zones (or of a zone and of none) in the folder, naming a file of each.
    """
    folder = Path(folder)
    images = folder_images(folder) if images is None else images
    if not images:
        raise PosesError(f"{what} {folder} holds no image; it needs images named {NAME_FORM} "
                         f"(VPR-datasets-downloader), or images and a {POSES_CSV}: {POSES_FORM}")
    names = []
    for image in images:
        path = folder / image
        if not Path(image).name.startswith("@"):
            raise PosesError(f"{path}: the name holds no position, and {what} {folder} has no {POSES_CSV}: name each "
                             f"image {NAME_FORM} (VPR-datasets-downloader), or give the folder a {POSES_CSV}")
        names.append(parse_name(Path(image).name, path))
    zones: dict[tuple, int] = {}
    for i, n in enumerate(names):
        zones.setdefault((n.zone_number, n.hemisphere), i)
    if len(zones) > 1:
        (za, a), (zb, b) = list(zones.items())[:2]
        raise PosesError(f"{what} {folder} mixes UTM zones: {folder / images[a]} is in {_zone_text(*za)} but "
                         f"{folder / images[b]} in {_zone_text(*zb)}; one folder must lie in one zone (evaluate each "
                         f"zone apart)")
    (zone, hemisphere), = zones
    position = np.array([[n.utm_east, n.utm_north] for n in names], dtype=np.float64)
    heading = np.array([n.heading_deg for n in names], dtype=np.float64)

    def text(v) -> str:
        return "" if v is None else f"{v:g}" if isinstance(v, float) else str(v)

    columns = {"utm_zone": [n.zone for n in names], "latitude": [text(n.latitude) for n in names],
               "longitude": [text(n.longitude) for n in names], "pano_id": [n.pano_id for n in names],
               "tile_num": [n.tile_num for n in names], "pitch": [text(n.pitch) for n in names],
               "roll": [text(n.roll) for n in names], "height": [text(n.height) for n in names],
               "datetime": [n.timestamp for n in names], "note": [n.note for n in names]}
    letters = tuple(sorted({n.zone_letter for n in names if n.zone_letter}))
    return NamedPoseTable(folder, list(images), position, heading, METRES, columns, zone, hemisphere, letters)


def read_folder(folder: str | os.PathLike, what: str = "image folder", every_image: bool = False) -> PoseTable:
    """The poses of an image folder: its ``poses.csv`` (:func:`~bev2pr.app.poses.read_poses`) when it has one,
    else its images' VPR-datasets-downloader names (:func:`read_named_folder`). Where both exist ``poses.csv`` is
    read, with a :class:`PoseSourceWarning` naming both.

    Args:
        folder: the folder. what: how messages name it (``--queries``). every_image: as ``read_poses`` (a folder
            read from its names always takes every image).

    Raises:
        PosesError: as :func:`~bev2pr.app.poses.read_poses` and :func:`read_named_folder`, and for a folder with
            neither a ``poses.csv`` nor an image named by the format.
    """
    folder = Path(folder)
    if not folder.is_dir() or not any(folder.iterdir()):
        return read_poses(folder, what, every_image)  # its message: not a folder, or empty
    images = folder_images(folder)
    named = [p for p in images if Path(p).name.startswith("@")]
    if (folder / POSES_CSV).is_file():
        table = read_poses(folder, what, every_image)
        if named:
            warnings.warn(f"{what} {folder} has a {POSES_CSV} and {len(named)} image(s) named by "
                          f"VPR-datasets-downloader (e.g. {named[0]}): reading {folder / POSES_CSV}, not the names",
                          PoseSourceWarning, stacklevel=2)
        return table
    if not named:
        raise PosesError(f"{what} {folder} holds no {POSES_CSV} and no image named {NAME_FORM} "
                         f"(VPR-datasets-downloader); it needs images and a {POSES_CSV}: {POSES_FORM}; or the "
                         f"position in each image's name")
    return read_named_folder(folder, what, images)


def to_metres_any(tables: list[PoseTable]) -> tuple[list[np.ndarray], dict]:
    """``(N, 2)`` ``x, y`` metres of each table in one frame, and its record (``results.json``'s ``frame``):
    :func:`~bev2pr.app.poses.to_metres` for ``poses.csv`` tables; the names' UTM east/north for
    VPR-datasets-downloader tables, which must all lie in one zone.

    Raises:
        PosesError: as ``to_metres``; a ``poses.csv`` folder beside a folder read from its names (their frames
            cannot be told to agree); names of two zones across the folders.
    """
    named = [t for t in tables if isinstance(t, NamedPoseTable)]
    if not named:
        return to_metres(tables)
    if len(named) < len(tables):
        csv = next(t for t in tables if not isinstance(t, NamedPoseTable))
        raise PosesError(f"{named[0].folder} is read from its VPR-datasets-downloader file names but {csv.path} is "
                         f"a {POSES_CSV}: give both folders in one format (positions in the names, or a {POSES_CSV} "
                         f"in each)")
    first = named[0]
    for t in named[1:]:
        if (t.zone, t.hemisphere) != (first.zone, first.hemisphere):
            raise PosesError(f"{first.folder / first.image[0]} is in UTM {_zone_text(first.zone, first.hemisphere)} "
                             f"but {t.folder / t.image[0]} in {_zone_text(t.zone, t.hemisphere)}: the database and "
                             f"the queries must lie in one zone")
    letters = tuple(sorted({v for t in named for v in t.zone_letters}))
    return [t.position.copy() for t in tables], _frame(first.zone, first.hemisphere, letters)


def check_headings(tables: list[PoseTable], flags: list[str]) -> None:
    """:class:`PosesError` naming the first image without a heading (``--max-heading-deg`` needs every one)."""
    for t, flag in zip(tables, flags):
        unknown = np.nonzero(~np.isfinite(t.heading_deg))[0]
        if not len(unknown):
            continue
        count = f"{len(unknown)} of {len(t)} images of {flag}"
        if isinstance(t, NamedPoseTable):
            raise PosesError(f"--max-heading-deg needs every image's heading, but the heading field of "
                             f"{t.where(unknown[0])} is empty ({count}; most VPR-datasets-downloader sets give "
                             f"none); drop --max-heading-deg")
        raise PosesError(f"--max-heading-deg needs every image's heading_deg, but {t.where(unknown[0])} has none "
                         f"({count}); fill the column, or drop --max-heading-deg")


def dataset_folders(root: str | os.PathLike, split: str = "test", what: str = "--dataset") -> tuple[Path, Path]:
    """``ROOT/images/<split>/database`` and ``…/queries`` of a VPR-datasets-downloader dataset root.

    Raises:
        PosesError: a missing root, split or folder, naming the path, the layout and the splits there are.
    """
    root = Path(root)
    if not root.is_dir():
        raise PosesError(f"{what} {root} is not a folder; a VPR-datasets-downloader dataset is {DATASET_LAYOUT}")
    images = root / "images"
    splits = sorted(p.name for p in images.iterdir() if p.is_dir()) if images.is_dir() else []
    base = images / split
    if not base.is_dir():
        have = f"its splits: {', '.join(splits)}" if splits else f"{images} holds no split folder"
        raise PosesError(f"{what} {root} has no {base} (the layout is {DATASET_LAYOUT}); {have}")
    for part in ("database", "queries"):
        if not (base / part).is_dir():
            raise PosesError(f"{what} {root} has no {base / part}; the layout is {DATASET_LAYOUT}")
    return base / "database", base / "queries"
