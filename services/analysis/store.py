"""The analysis service's store: one SQLite file under SLR_DATA_DIR (remapping tables now;
jobs and results as they land)."""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import uuid
from pathlib import Path

from services.core.labels import BUILTIN_TABLES, RemappingTable
from services.core.messages import JobStatus

SCHEMA = """
CREATE TABLE IF NOT EXISTS remappings (
    name TEXT PRIMARY KEY,
    mapping TEXT NOT NULL,
    created TEXT NOT NULL DEFAULT (datetime('now'))
);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    request TEXT NOT NULL,
    result TEXT,
    message TEXT NOT NULL DEFAULT '',
    created TEXT NOT NULL DEFAULT (datetime('now')),
    updated TEXT NOT NULL DEFAULT (datetime('now')),
    plan TEXT
);
"""
BUSY_TIMEOUT_S = 30.0
JOB_ID_LENGTH = 12
JOB_ID_PATTERN = re.compile(rf"^[0-9a-f]{{{JOB_ID_LENGTH}}}$")  # a uuid4's first hex digits
JOB_FIELDS = (
    "id",
    "kind",
    "status",
    "progress",
    "request",
    "result",
    "message",
    "created",
    "updated",
    "plan",
)


def plain(value):
    """numpy scalars and anything else JSON lacks, as plain values."""
    return value.item() if hasattr(value, "item") else str(value)


class BuiltinTableError(ValueError):
    """`identity` and `paper` always exist and cannot be changed or deleted."""


class Store:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        # the service and its job processes write the same file: with WAL, readers never wait
        # for a writer, and a writer waits for another instead of failing at once
        self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=BUSY_TIMEOUT_S)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.executescript(SCHEMA)
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(jobs)")}
        if "plan" not in columns:  # older store files lack the column
            self._db.execute("ALTER TABLE jobs ADD COLUMN plan TEXT")
        self._db.commit()

    def close(self) -> None:
        self._db.close()

    # ------------------------------------------------------------ jobs

    def create_job(self, kind: str, request: dict) -> str:
        job_id = uuid.uuid4().hex[:JOB_ID_LENGTH]
        with self._lock:
            self._db.execute(
                "INSERT INTO jobs (id, kind, status, request) VALUES (?, ?, ?, ?)",
                (job_id, kind, JobStatus.QUEUED, json.dumps(request)),
            )
            self._db.commit()
        return job_id

    def update_job(self, job_id: str, **fields) -> None:
        for name in ("result", "plan"):
            if fields.get(name) is not None:
                fields[name] = json.dumps(fields[name], default=plain)
        names = ", ".join(f"{k} = ?" for k in fields)
        with self._lock:
            self._db.execute(
                f"UPDATE jobs SET {names}, updated = datetime('now') WHERE id = ?",
                (*fields.values(), job_id),
            )
            self._db.commit()

    def job(self, job_id: str) -> dict | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {', '.join(JOB_FIELDS)} FROM jobs WHERE id = ?", (job_id,)
            ).fetchone()
        return self._job(row) if row else None

    def jobs(self, kinds: tuple[str, ...]) -> list[dict]:
        marks = ", ".join("?" for _ in kinds)
        with self._lock:
            rows = self._db.execute(
                f"SELECT {', '.join(JOB_FIELDS)} FROM jobs WHERE kind IN ({marks}) "
                "ORDER BY created, id",
                kinds,
            ).fetchall()
        return [self._job(r) for r in rows]

    def interrupt_unfinished(self) -> int:
        """After a restart: jobs that were queued or running are marked interrupted."""
        with self._lock:
            cursor = self._db.execute(
                "UPDATE jobs SET status = ?, message = 'the service restarted', "
                "updated = datetime('now') WHERE status IN (?, ?)",
                (JobStatus.INTERRUPTED, JobStatus.QUEUED, JobStatus.RUNNING),
            )
            self._db.commit()
        return cursor.rowcount

    @staticmethod
    def _job(row) -> dict:
        job = dict(zip(JOB_FIELDS, row, strict=True))
        job["request"] = json.loads(job["request"])
        job["result"] = json.loads(job["result"]) if job["result"] else None
        job["plan"] = json.loads(job["plan"]) if job["plan"] else None
        return job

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
