"""SIGKILL at any moment: the response cache and atomically written records stay readable."""

from __future__ import annotations

import json
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from vlmplan.models.cache import ResponseCache

ROOT = Path(__file__).resolve().parents[2]
WRITER = """
import json, sys, threading
from pathlib import Path
from vlmplan.models.cache import ResponseCache
from vlmplan.records import write_atomic

out = Path(sys.argv[1])
cache = ResponseCache(out / "cache")
def hammer(worker):
    n = 0
    while True:
        cache.put(f"{worker}-{n}-{sys.argv[2]}", "m", {"text": "x" * 5000, "n": n})
        write_atomic(out / f"record-{worker}.json", json.dumps({"n": n, "pad": "y" * 200_000}))
        n += 1
threads = [threading.Thread(target=hammer, args=(w,), daemon=True) for w in range(3)]
for t in threads: t.start()
print("started", flush=True)
for t in threads: t.join()
"""


def integrity(path: Path) -> str:
    with sqlite3.connect(path) as db:
        return db.execute("PRAGMA integrity_check").fetchone()[0]


def test_sigkill_never_leaves_a_broken_cache_or_a_partial_record(tmp_path):
    rng = random.Random(7)
    entries = 0
    for round_ in range(6):
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(tmp_path), str(round_)],
            cwd=ROOT, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert proc.stdout.readline().strip() == "started"
        time.sleep(rng.uniform(0.3, 1.5))
        proc.send_signal(signal.SIGKILL)
        proc.wait()

        assert integrity(tmp_path / "cache" / "responses.sqlite") == "ok"
        cache = ResponseCache(tmp_path / "cache")  # opens, and reads what was committed
        assert len(cache) > entries
        entries = len(cache)
        assert cache.get(f"0-0-{round_}") == {"text": "x" * 5000, "n": 0}
        for record in tmp_path.glob("record-*.json"):
            assert json.loads(record.read_text())["pad"] == "y" * 200_000  # never half a file
    leftovers = [p.name for p in tmp_path.glob(".record-*")]
    assert len(leftovers) <= 6 * 3  # temp files of writes cut short: ignored, never read
