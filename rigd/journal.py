"""The journal: cycle history, transitions and the last known rig state, in SQLite.

WAL mode with ``synchronous=FULL``: a transition that returned is on disk, so a daemon killed
at any moment knows on restart which state it left the rig in. All SQLite work runs on one
thread of the journal's own, in order; the event loop only awaits it, and the e-stop path
never waits for it.

A file that is not a rigd journal, is corrupt, or cannot be written is a
:class:`~rigd.errors.JournalError` at start-up; it is never replaced silently.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import os
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from rigd.errors import JournalError

T = TypeVar("T")
SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cycles (
    cycle INTEGER PRIMARY KEY AUTOINCREMENT,
    profile TEXT NOT NULL,
    started REAL NOT NULL,
    ended REAL,
    outcome TEXT,
    reason TEXT,
    durations TEXT,
    faults TEXT,
    extra TEXT
);
CREATE TABLE IF NOT EXISTS transitions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    cycle INTEGER,
    t_wall REAL NOT NULL,
    t_mono REAL NOT NULL,
    source TEXT NOT NULL,
    target TEXT NOT NULL,
    reason TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS rig_state (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    state TEXT NOT NULL,
    cycle INTEGER,
    latched TEXT,
    held TEXT,
    running INTEGER NOT NULL DEFAULT 1,
    t_wall REAL NOT NULL
);
"""


class Journal:
    """The daemon's journal at ``path`` (``<state_dir>/journal.sqlite3``)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._db: sqlite3.Connection | None = None
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="journal")
        self._pending: set[asyncio.Future[Any]] = set()

    # -- lifecycle ------------------------------------------------------------------------
    def open_sync(self) -> None:
        """Open (creating if new) and check the journal. Raises JournalError."""
        self._pool.submit(self._open).result()

    def _open(self) -> None:
        folder = self.path.parent
        if not folder.is_dir():
            raise JournalError(f"journal folder {folder} does not exist")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise JournalError(f"journal folder {folder} is not writable by uid {os.getuid()}")
        if self.path.exists() and not os.access(self.path, os.R_OK | os.W_OK):
            raise JournalError(f"journal {self.path} is not readable and writable")
        db: sqlite3.Connection | None = None
        try:
            db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            # checks first, read-only: a file that is refused is left exactly as it was
            ok = db.execute("PRAGMA quick_check").fetchone()[0]
            if ok != "ok":
                first = str(ok).splitlines()[0] if str(ok) else "?"
                raise JournalError(f"journal {self.path} is corrupt ({first}); move it away to "
                                   "start a new one (it is never replaced automatically)")
            tables = {r[0] for r in db.execute(
                "SELECT name FROM sqlite_master WHERE type='table'")} - {"sqlite_sequence"}
            if tables and "meta" not in tables:
                raise JournalError(f"journal {self.path} is an SQLite database but not a rigd "
                                   f"journal (tables: {', '.join(sorted(tables))}); it is never "
                                   "taken over")
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            db.executescript(_SCHEMA)
            row = db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            if row is None:
                db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            elif row[0] != str(SCHEMA_VERSION):
                raise JournalError(f"journal {self.path} has schema {row[0]}, this rigd "
                                   f"writes {SCHEMA_VERSION}")
        except sqlite3.DatabaseError as exc:
            if db is not None:
                db.close()
            raise JournalError(f"journal {self.path} cannot be used: {exc} (move it away to "
                               "start a new one; it is never replaced automatically)") from None
        except JournalError:
            if db is not None:
                db.close()
            raise
        self._db = db

    async def close(self) -> None:
        """Write what is pending, then close the database."""
        if self._pending:
            await asyncio.gather(*list(self._pending), return_exceptions=True)
        if self._db is not None:
            await self._run(self._close)
        self._pool.shutdown(wait=True)

    def _close(self) -> None:
        if self._db is not None:
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            self._db.close()
            self._db = None

    def track(self, fut: asyncio.Future[Any]) -> None:
        """Keep a fire-and-forget write alive until it is done (close waits for it)."""
        self._pending.add(fut)
        fut.add_done_callback(self._pending.discard)

    async def _run(self, fn: Callable[[], T]) -> T:
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(self._pool, fn)
        except sqlite3.Error as exc:
            raise JournalError(f"journal {self.path}: write failed: {exc}") from exc

    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            raise JournalError(f"journal {self.path} is not open")
        return self._db

    # -- writes ---------------------------------------------------------------------------
    async def begin_cycle(self, profile: str) -> int:
        """Record a new cycle; returns its number."""
        def w() -> int:
            cur = self._conn().execute("INSERT INTO cycles (profile, started) VALUES (?, ?)",
                                       (profile, time.time()))
            assert cur.lastrowid is not None
            return cur.lastrowid
        return await self._run(w)

    async def end_cycle(self, cycle: int, outcome: str, reason: str,
                        durations: dict[str, float], faults: list[str],
                        extra: dict[str, Any] | None = None) -> None:
        """Record a cycle's end, outcome, time per state (s) and faults."""
        def w() -> None:
            self._conn().execute(
                "UPDATE cycles SET ended=?, outcome=?, reason=?, durations=?, faults=?, extra=? "
                "WHERE cycle=?",
                (time.time(), outcome, reason, json.dumps(durations), json.dumps(faults),
                 json.dumps(extra or {}), cycle))
        await self._run(w)

    async def transition(self, cycle: int | None, source: str, target: str, reason: str) -> None:
        """Record one state transition."""
        t_wall, t_mono = time.time(), time.monotonic()

        def w() -> None:
            self._conn().execute(
                "INSERT INTO transitions (cycle, t_wall, t_mono, source, target, reason) "
                "VALUES (?, ?, ?, ?, ?, ?)", (cycle, t_wall, t_mono, source, target, reason))
        await self._run(w)

    async def set_state(self, state: str, cycle: int | None, latched: dict[str, Any] | None,
                        held: str | None, running: bool = True) -> None:
        """Record the rig's present state (what a restarted daemon reads)."""
        def w() -> None:
            self._conn().execute(
                "INSERT INTO rig_state (id, state, cycle, latched, held, running, t_wall) "
                "VALUES (1, ?, ?, ?, ?, ?, ?) ON CONFLICT(id) DO UPDATE SET state=excluded.state,"
                " cycle=excluded.cycle, latched=excluded.latched, held=excluded.held, "
                "running=excluded.running, t_wall=excluded.t_wall",
                (state, cycle, json.dumps(latched) if latched else None, held, int(running),
                 time.time()))
        await self._run(w)

    # -- reads ----------------------------------------------------------------------------
    def last_state_sync(self) -> dict[str, Any] | None:
        """The last recorded rig state, or None for a new journal."""
        def r() -> dict[str, Any] | None:
            row = self._conn().execute(
                "SELECT state, cycle, latched, held, running, t_wall FROM rig_state WHERE id=1"
            ).fetchone()
            if row is None:
                return None
            return {"state": row[0], "cycle": row[1],
                    "latched": json.loads(row[2]) if row[2] else None, "held": row[3],
                    "running": bool(row[4]), "t_wall": row[5]}
        return self._pool.submit(r).result()

    async def history(self, limit: int = 20, before: int | None = None) -> list[dict[str, Any]]:
        """The last ``limit`` cycles, newest first."""
        def r() -> list[dict[str, Any]]:
            q = ("SELECT cycle, profile, started, ended, outcome, reason, durations, faults, "
                 "extra FROM cycles")
            args: list[Any] = []
            if before is not None:
                q += " WHERE cycle < ?"
                args.append(before)
            q += " ORDER BY cycle DESC LIMIT ?"
            args.append(limit)
            out = []
            for row in self._conn().execute(q, args):
                out.append({
                    "cycle": row[0], "profile": row[1], "started": row[2], "ended": row[3],
                    "outcome": row[4] or "running", "reason": row[5] or "",
                    "durations_s": json.loads(row[6]) if row[6] else {},
                    "faults": json.loads(row[7]) if row[7] else [],
                    **(json.loads(row[8]) if row[8] else {}),
                })
            return out
        return await self._run(r)

    async def transitions(self, cycle: int) -> list[dict[str, Any]]:
        """Every transition of one cycle, in order."""
        def r() -> list[dict[str, Any]]:
            rows = self._conn().execute(
                "SELECT t_wall, source, target, reason FROM transitions WHERE cycle=? "
                "ORDER BY id", (cycle,))
            return [{"t": t, "from": s, "to": d, "reason": why} for t, s, d, why in rows]
        return await self._run(r)

    async def close_open_cycles(self, outcome: str, reason: str) -> None:
        """Mark cycles that never ended (the daemon died) with ``outcome``."""
        def w() -> None:
            self._conn().execute(
                "UPDATE cycles SET ended=?, outcome=?, reason=? WHERE outcome IS NULL",
                (time.time(), outcome, reason))
        await self._run(w)
