"""Trial threads that finish together hand their records to one writer, so the scenario's
outcomes, searched after the flush, hold every trial of the job (seen: two trials of a rerun
finishing at once made two writers; the flush waited for one, and the other trial's older,
invalid record was counted)."""

from __future__ import annotations

import dataclasses
import threading
import time

from tests.analysis.test_summary import record
from vlmplan import tracking
from vlmplan.run import description_of
from vlmplan.scenario import scenario_of

TRIALS = 8


class SlowWriter(tracking.Writer):
    """A writer that takes a while to start: the window in which another trial thread finds
    no writer yet."""

    made = 0

    def __init__(self, *args, **kwargs) -> None:
        SlowWriter.made += 1
        time.sleep(0.2)
        super().__init__(*args, **kwargs)


def test_trials_that_finish_together_are_all_in_the_outcomes_after_the_flush(make_cfg, monkeypatch):
    monkeypatch.setattr(tracking, "Writer", SlowWriter)
    monkeypatch.setattr(SlowWriter, "made", 0)
    cfg = make_cfg()
    tracker = tracking.Tracker(cfg, scenario_of(cfg), {**description_of(cfg), "model_string": "x"})
    tracker.resume_or_start_scenario(rerun=False)
    together = threading.Barrier(TRIALS)

    def finish(trial: int) -> None:
        done = dataclasses.replace(record(trial), scenario=tracker.scenario.key)
        together.wait()
        tracker.log_trial(done, {})

    threads = [threading.Thread(target=finish, args=(i,)) for i in range(TRIALS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    outcomes = tracker.scenario_outcomes()  # flushes first
    tracker.close()
    assert SlowWriter.made == 1
    assert len(outcomes) == TRIALS
