"""The first-answer store under processes with many threads each."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = """
import json, sys, threading, time
from vlmplan.models.base import Reply
from vlmplan.planning.pairing import FirstAnswers

directory, first, second = sys.argv[1:4]
store = FirstAnswers(directory)
out = {}

def ask(key):
    time.sleep(1.0)  # the model's wait, with the key's lock held
    return Reply("plan for " + key)

def run(key):
    try:
        reply, source = store.answer(key, "trial of " + first, lambda: ask(key))
        out[key] = "reused" if source else "asked"
    except Exception as err:
        out[key] = "error " + repr(err)

one = threading.Thread(target=run, args=(first,))
one.start()
time.sleep(0.3)
two = threading.Thread(target=run, args=(second,))
two.start()
one.join()
two.join()
print(json.dumps(out))
"""


def test_two_processes_waiting_on_each_others_keys_both_get_their_answers(tmp_path: Path):
    """Process A asks for key 1 then waits for key 2, process B the other way round. POSIX
    locks belong to processes, so the kernel calls it a deadlock (EDEADLK) although each ask
    ends: the store waits and tries again, and each key is asked once in all."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", SCRIPT, str(tmp_path), a, b],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for a, b in (("key-one", "key-two"), ("key-two", "key-one"))
    ]
    results = []
    for proc in procs:
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        results.append(json.loads(out.strip().splitlines()[-1]))
    outcomes = [r[k] for r in results for k in r]
    assert not [o for o in outcomes if o.startswith("error")], results
    assert sorted(outcomes) == ["asked", "asked", "reused", "reused"], results
