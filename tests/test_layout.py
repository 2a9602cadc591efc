"""The rule of the house (docs/DESIGN.md, "Layout"): every import statement of src/bev2pr, function-level ones
included, points down the table of rooms, and the table lists every room."""
import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "bev2pr"
DESIGN = ROOT / "docs" / "DESIGN.md"


def _rooms() -> dict[str, set[str]]:
    """``{room: rooms it may import}`` from the table between the ``rooms`` markers of docs/DESIGN.md."""
    text = DESIGN.read_text()
    table = text[text.index("<!-- rooms: begin -->"):text.index("<!-- rooms: end -->")]
    rooms = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        allowed = set() if cells[2] in ("—", "-", "") else {a.strip() for a in cells[2].split(",")}
        for name in re.findall(r"`([^`]+)`", cells[0]):
            rooms[name.removesuffix(".py").rstrip("/")] = allowed
    return rooms


def _room_of(path: Path) -> str:
    return path.relative_to(SRC).with_suffix("").parts[0]


def _imports(source: str, package: list[str]) -> list[tuple[int, str]]:
    """``(line, module)`` of every import statement of ``source`` (a module of ``package``), wherever it stands;
    relative ones resolved."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            module = ".".join([*base, node.module] if node.module else base)
            if module == "bev2pr":  # `from bev2pr import x`: x may be a room
                out += [(node.lineno, f"bev2pr.{a.name}") for a in node.names]
            else:
                out.append((node.lineno, module))
    return out


def test_the_table_lists_every_room():
    rooms = _rooms()
    present = {_room_of(p) for p in SRC.rglob("*.py")} - {"__init__"}
    assert present - set(rooms) == set(), "rooms missing from docs/DESIGN.md's table"
    assert set(rooms) - present == set(), "the table names rooms that do not exist"
    unknown = {a for allowed in rooms.values() for a in allowed} - set(rooms)
    assert unknown == set(), f"the table's 'may import' column names no room: {unknown}"


def test_every_import_points_down():
    rooms = _rooms()
    bad = []
    for path in sorted(SRC.rglob("*.py")):
        room = _room_of(path)
        package = ["bev2pr", *path.relative_to(SRC).with_suffix("").parts[:-1]]
        for line, module in _imports(path.read_text(), package):
            parts = module.split(".")
            if parts[0] != "bev2pr" or len(parts) == 1 or parts[1] == "__version__":
                continue
            target = parts[1]
            if target == room or room == "__init__" or target not in rooms:
                continue  # inside its own room; the package root; `from bev2pr import __version__`
            if target not in rooms.get(room, set()):
                bad.append(f"{path.relative_to(ROOT)}:{line} ({room}) imports {module}")
    assert bad == [], "imports against the house rule:\n" + "\n".join(bad)


def test_the_checker_sees_function_level_and_relative_imports():
    """The walk finds what a check of ``sys.modules`` after import would miss: imports inside functions and
    under ``TYPE_CHECKING``, and relative ones."""
    source = ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from bev2pr.data.index import VPRIndex\n"
              "def f():\n    import bev2pr.data\n    from ..data import index\n    from bev2pr import data\n")
    found = sorted(m for _, m in _imports(source, ["bev2pr", "vpr"]))
    assert found == ["bev2pr.data", "bev2pr.data", "bev2pr.data", "bev2pr.data.index", "typing"]


def test_the_bottom_imports_nothing_heavy():
    """Importing the shared vocabulary and the metric loads no model, dataset code, devkit or torch."""
    code = ("import sys\nimport bev2pr.errors, bev2pr.geometry, bev2pr.protocol\n"
            "print(sorted(m for m in ('torch', 'timm', 'lightning', 'nuscenes', 'cv2') if m in sys.modules))\n"
            "import bev2pr.eval\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('timm', 'nuscenes', 'lightning')\n"
            "             or m.startswith(('bev2pr.data', 'bev2pr.bev', 'bev2pr.vpr'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "[]"], out.stdout
