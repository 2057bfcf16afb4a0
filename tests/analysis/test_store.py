import sqlite3

from services.analysis.store import Store


def test_a_store_from_before_plans_gains_the_column_and_keeps_its_jobs(tmp_path):
    path = tmp_path / "analysis.sqlite"
    old = sqlite3.connect(path)
    old.execute(
        "CREATE TABLE jobs (id TEXT PRIMARY KEY, kind TEXT NOT NULL, status TEXT NOT NULL, "
        "progress REAL NOT NULL DEFAULT 0, request TEXT NOT NULL, result TEXT, "
        "message TEXT NOT NULL DEFAULT '', created TEXT NOT NULL DEFAULT (datetime('now')), "
        "updated TEXT NOT NULL DEFAULT (datetime('now')))"
    )
    old.execute(
        "INSERT INTO jobs (id, kind, status, request) "
        "VALUES ('0123456789ab', 'search', 'done', '{}')"
    )
    old.commit()
    old.close()
    store = Store(path)
    assert store.job("0123456789ab")["plan"] is None
    job = store.create_job("reproduction", {"part": "paper"})
    store.update_job(job, plan={"models": 7, "cached": 0, "seconds": 60.0})
    assert store.job(job)["plan"] == {"models": 7, "cached": 0, "seconds": 60.0}
    store.close()
    assert Store(path).job("0123456789ab")["kind"] == "search"  # opened again: no second ALTER
