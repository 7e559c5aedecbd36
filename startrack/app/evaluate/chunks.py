"""On-disk chunk records of an evaluation: written as chunks finish, read back by ``--resume``.

Every finished chunk (runs ``a … b-1`` of one test, or random fields of the false-match
Monte-Carlo) is one JSON file ``OUT/chunks/<kind>-test<N>-<a>-<b-1>.json`` written
atomically (:func:`startrack.io_util.atomic_write_json`), holding its records and the
hash of what made them (:func:`config_hash`: the evaluation settings and the test's
scene, not the number of runs). A resumed evaluation keeps the records of every file
whose hash matches and runs only the runs no file holds, so a killed evaluation loses
at most the chunks that were in flight, and the resumed summary equals an
uninterrupted one (run ``(test, r)`` depends only on the seed, see
:func:`startrack.app.evaluate.runs.run_rng`). Asking for more runs than before
(``--runs``) with ``--resume`` extends an evaluation.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

from startrack.app.evaluate.config import EvalConfig, TestCase
from startrack.io_util import atomic_write_json, to_jsonable

CHUNK_FORMAT = 1
CHUNK_SUBDIR = "chunks"
KINDS = ("runs", "false")
#: the record field holding the run index of each kind
INDEX_FIELD = {"runs": "run", "false": "field"}
#: config fields that do not change any record: a resume may change them
_FREE_FIELDS = ("runs", "false_fields")


def config_hash(config: EvalConfig, case: TestCase) -> str:
    """Hash (16 hex digits) of what the records of ``case`` depend on: the settings (not the run counts), the scene."""
    settings = {k: v for k, v in asdict(config).items() if k not in _FREE_FIELDS}
    text = json.dumps(
        {"format": CHUNK_FORMAT, "config": settings, "test": int(case.number), "scene": repr(case.scene)},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def count_of(config: EvalConfig, kind: str) -> int:
    """Runs (``"runs"``) or random fields (``"false"``) per test."""
    return config.runs if kind == "runs" else config.false_fields


class ChunkStore:
    """The chunk files of an evaluation under ``out_dir/chunks/``.

    Parameters
    ----------
    out_dir : path
        The evaluation's output folder.
    cases : list of TestCase
    config : EvalConfig
    """

    def __init__(self, out_dir, cases, config: EvalConfig):
        self.dir = Path(out_dir) / CHUNK_SUBDIR
        self.config = config
        self.hashes = {c.number: config_hash(config, c) for c in cases}

    def path(self, kind: str, test: int, runs: range) -> Path:
        """The file of the chunk of runs ``runs`` (a range) of ``test``."""
        return self.dir / f"{kind}-test{int(test)}-{runs.start:07d}-{runs.stop - 1:07d}.json"

    def write(self, kind: str, test: int, runs: range, records: list) -> list[dict]:
        """Write a finished chunk atomically; its records as plain JSON data (what a resume reads back)."""
        payload = to_jsonable(
            {
                "format": CHUNK_FORMAT,
                "config_hash": self.hashes[test],
                "kind": kind,
                "test": int(test),
                "runs": [runs.start, runs.stop],
                "records": records,
            }
        )
        atomic_write_json(self.path(kind, test, runs), payload, indent=None)
        return payload["records"]

    def clear(self) -> int:
        """Remove the chunk files of an earlier evaluation (a fresh start); how many."""
        files = sorted(self.dir.glob("*.json")) if self.dir.is_dir() else []
        for p in files:
            p.unlink()
        return len(files)

    def load(self) -> tuple[dict, set, int]:
        """``(records by kind, done {(kind, test, run)}, files used)`` of the chunk files that match.

        Files of other settings or scenes (another hash), unreadable files and the
        runs beyond this evaluation's counts are ignored.
        """
        got: dict = {k: [] for k in KINDS}
        done: set = set()
        used = 0
        for p in sorted(self.dir.glob("*.json")) if self.dir.is_dir() else []:
            d = self._read(p)
            if d is None:
                continue
            kind, test = d["kind"], d["test"]
            limit = count_of(self.config, kind)
            a, b = int(d["runs"][0]), min(int(d["runs"][1]), limit)
            got[kind] += [r for r in d["records"] if r[INDEX_FIELD[kind]] < limit]
            done.update((kind, test, r) for r in range(a, b))
            used += 1
        return got, done, used

    def _read(self, path: Path) -> dict | None:
        """The chunk file's content when it matches this evaluation, else None."""
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        ok = (
            isinstance(d, dict)
            and d.get("format") == CHUNK_FORMAT
            and d.get("kind") in KINDS
            and d.get("test") in self.hashes
            and d.get("config_hash") == self.hashes[d["test"]]
            and isinstance(d.get("runs"), list)
            and isinstance(d.get("records"), list)
        )
        return d if ok else None


__all__ = ["ChunkStore", "config_hash", "CHUNK_SUBDIR", "CHUNK_FORMAT"]
