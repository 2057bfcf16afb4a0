"""docs/design.md holds the contracts the code refers to: its labels table is the code's, its
REST and CLI tables name every route and command, and every reference to a design document
points at one the repository contains, at a section it has."""

from __future__ import annotations

import re
from pathlib import Path

from services.analysis.app import create_app
from services.cli import app as cli_app
from services.core.labels import CARLA_LABELS, PAPER
from services.core.settings import Settings

REPO = Path(__file__).resolve().parents[2]
DESIGN = REPO / "docs" / "design.md"
SEARCHED = ("services", "tests", "bench", "scripts", "docs", "docker")
TOP_FILES = ("README.md", "Makefile", "Dockerfile", "docker-compose.yml", "pyproject.toml")
TEXT_SUFFIXES = {".py", ".md", ".sh", ".yml", ".yaml", ".toml", ".txt", ".cfg", ""}


def text_files() -> list[Path]:
    files = [REPO / name for name in TOP_FILES if (REPO / name).exists()]
    for folder in SEARCHED:
        for path in sorted((REPO / folder).rglob("*")):
            if path.is_file() and path.suffix in TEXT_SUFFIXES and "__pycache__" not in path.parts:
                files.append(path)
    return files


def design_sections() -> set[str]:
    return set(re.findall(r"^#+ (\d+(?:\.\d+)?)\.? ", DESIGN.read_text(), flags=re.MULTILINE))


def test_no_file_points_at_a_design_document_the_repository_lacks() -> None:
    # Built in two parts so that this file does not match itself.
    pattern = re.compile(r"\b[\w./-]*" + "DESIGN" + r"(?:\.md\b|'s\b)")
    found = []
    for path in text_files():
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            for match in pattern.finditer(line):
                name = match.group(0).removesuffix("'s")
                if not name.endswith(".md") or not (REPO / name).exists():
                    found.append(f"{path.relative_to(REPO)}:{number}: {match.group(0)}")
    assert not found, "references to a design document not in the repository:\n" + "\n".join(found)


def test_every_design_section_referred_to_exists() -> None:
    sections = design_sections()
    pattern = re.compile(r"design\.md,? section (\d+(?:\.\d+)?)")
    missing = []
    for path in text_files():
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            missing += [
                f"{path.relative_to(REPO)}:{number}: section {s}"
                for s in pattern.findall(line)
                if s not in sections
            ]
    assert not missing, "docs/design.md has no such section:\n" + "\n".join(missing)


def test_the_labels_table_is_the_code_s() -> None:
    rows = re.findall(
        r"^\| (\d+) \| (\w+) \| (\d+),(\d+),(\d+) \| (\w+) \|$",
        DESIGN.read_text(),
        flags=re.MULTILINE,
    )
    table = [(int(i), name, (int(r), int(g), int(b)), remap) for i, name, r, g, b, remap in rows]
    code = [(x.id, x.name, x.color, PAPER.as_dict()[x.name]) for x in CARLA_LABELS]
    assert table == code


def test_the_rest_table_names_every_route(tmp_path) -> None:
    text = DESIGN.read_text()
    section = text[text.index("### 3.3 REST") : text.index("### 3.4 CLI")]
    mentioned = set()
    for methods, path in re.findall(r"`((?:[A-Z]+\\?\|?)+) (/[^` ]*)", section):
        for method in methods.replace("\\", "").split("|"):
            mentioned.add((method, re.sub(r"\{\w+\}", "{}", path)))
    paths = create_app(Settings(data_dir=tmp_path)).openapi()["paths"]
    served = {
        (method.upper(), re.sub(r"\{\w+\}", "{}", path))
        for path, operations in paths.items()
        for method in operations
    }
    assert len(served) > 10
    missing = sorted(served - mentioned)
    assert not missing, f"routes not in design.md: {missing}"


def test_the_cli_table_names_every_command() -> None:
    text = DESIGN.read_text()
    section = text[text.index("### 3.4 CLI") :]
    for command in cli_app.registered_commands:
        name = command.name or command.callback.__name__.replace("_", "-")
        assert f"| `slr {name}" in section, f"slr {name} not in design.md section 3.4"
