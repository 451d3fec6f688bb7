"""The learner's stall metric reaches a sweep's progress file (what `spf sweep status` reads) and is 0 again once
a batch is accepted; the StallWatch itself reports only a real stall (budget left, actors up, no batch)."""
from __future__ import annotations

import json

import pytest

from services.experiments.sweep_progress import PROGRESS_FILE, SweepBoard, write_progress
from services.learner.credits import CreditLedger
from services.learner.stall import STALL_S, StallWatch
from services.protocol import codec, keys, messages


@pytest.mark.quick
def test_a_learners_stall_reaches_the_sweeps_progress_file(tmp_path):
    board = SweepBoard({"r": 100})
    metrics = messages.Metrics(messages.Stamper("r", "learner")(), values={"env_steps": 40, "stalled_s": 45.0})
    board.on_message(keys.metrics_key("r", keys.LEARNER_SERVICE), codec.encode(metrics))
    write_progress(tmp_path, board.runs["r"])
    assert json.loads((tmp_path / PROGRESS_FILE).read_text())["stalled_s"] == 45.0


@pytest.mark.quick
def test_the_watch_reports_a_stall_only_with_budget_left_and_an_actor_up():
    ledger = CreditLedger(100)
    watch = StallWatch(0.0)
    watch.report(ledger, 0.0)
    assert watch.report(ledger, STALL_S + 1) == 0.0  # nobody is up: waiting for actors is no stall
    ledger.set_alive("a", True, 0.0)
    assert watch.report(ledger, STALL_S + 1) == pytest.approx(STALL_S + 1)
    ledger.env_steps = 100
    watch.report(ledger, STALL_S + 2)
    assert watch.report(ledger, 3 * STALL_S) == 0.0  # the budget is received: done, not stalled
