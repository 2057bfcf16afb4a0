"""The analysis service's store: one SQLite file under SLR_DATA_DIR (remapping tables now;
jobs and results as they land)."""

from __future__ import annotations

import json
import sqlite3
import threading
from pathlib import Path

from services.core.labels import BUILTIN_TABLES, RemappingTable

SCHEMA = """
CREATE TABLE IF NOT EXISTS remappings (
    name TEXT PRIMARY KEY,
    mapping TEXT NOT NULL,
    created TEXT NOT NULL DEFAULT (datetime('now'))
);
"""


class BuiltinTableError(ValueError):
    """`identity` and `paper` always exist and cannot be changed or deleted."""


class Store:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False)
        self._db.executescript(SCHEMA)
        self._db.commit()

    def close(self) -> None:
        self._db.close()

    def tables(self) -> list[RemappingTable]:
        with self._lock:
            rows = self._db.execute("SELECT name, mapping FROM remappings ORDER BY name").fetchall()
        user = [RemappingTable.from_mapping(name, json.loads(mapping)) for name, mapping in rows]
        return [*BUILTIN_TABLES.values(), *user]

    def table(self, name: str) -> RemappingTable | None:
        if name in BUILTIN_TABLES:
            return BUILTIN_TABLES[name]
        with self._lock:
            row = self._db.execute(
                "SELECT mapping FROM remappings WHERE name = ?", (name,)
            ).fetchone()
        return RemappingTable.from_mapping(name, json.loads(row[0])) if row else None

    def put_table(self, table: RemappingTable) -> bool:
        """Create or replace; True when it was created."""
        if table.name in BUILTIN_TABLES:
            raise BuiltinTableError(f"{table.name!r} is built in and cannot be replaced")
        with self._lock:
            existed = self._db.execute(
                "SELECT 1 FROM remappings WHERE name = ?", (table.name,)
            ).fetchone()
            self._db.execute(
                "INSERT OR REPLACE INTO remappings (name, mapping) VALUES (?, ?)",
                (table.name, json.dumps(table.as_dict())),
            )
            self._db.commit()
        return existed is None

    def delete_table(self, name: str) -> bool:
        if name in BUILTIN_TABLES:
            raise BuiltinTableError(f"{name!r} is built in and cannot be deleted")
        with self._lock:
            cursor = self._db.execute("DELETE FROM remappings WHERE name = ?", (name,))
            self._db.commit()
        return cursor.rowcount > 0
