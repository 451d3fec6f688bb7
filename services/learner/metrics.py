"""What the learner reports on its metrics stream each second: the training's losses, the latest
evaluation and future fit, and every counter of refused or lost input (what `spf up`'s table and
TensorBoard show)."""
from __future__ import annotations

import logging

import numpy as np

from .state import LearnerState

log = logging.getLogger("spf.learner")


def learner_metrics(learner: LearnerState) -> dict[str, float]:
    values: dict[str, float] = {k: float(v) for k, v in learner.trainer.metrics.items() if np.isfinite(v)}
    values.update(learner.evaluator.metrics())
    values.update(learner.future_fit.values)
    values.update(progress(learner))
    values.update(refusals(learner))
    return values


def progress(learner: LearnerState) -> dict[str, float]:
    inbox = learner.ports.inbox
    return {"env_steps": learner.env_steps, "rl_updates": int(learner.agent.rl_updates),
            "aux_updates": int(learner.agent.aux.updates), "updates_per_s": learner.last_update_rate,
            "policy_version": learner.version, "replay_size": len(learner.buffer), "inbox": inbox.qsize(),
            "actors_alive": learner.ledger.alive, "stalled_s": learner.marks.stall.last}


def refusals(learner: LearnerState) -> dict[str, float]:
    ledger = learner.ledger
    values = {"inbox_dropped": learner.ports.inbox.dropped, "gaps": ledger.gaps, "duplicates": ledger.duplicates,
              "over_credit": ledger.over_credit, "over_credit_steps": ledger.over_credit_steps,
              "stale": learner.schedule.stale, "wrong_sender": ledger.wrong_sender,
              "implausible_seq": ledger.implausible_seq, "lapsed": ledger.lapsed, "voided": ledger.voided,
              "voided_steps": ledger.voided_steps,
              "nonfinite_updates": learner.trainer.nonfinite_updates, "restores": learner.restores,
              "weights_refused": learner.unpublishable}
    values.update({f"rejected_{k}": v for k, v in learner.intake.rejects.counts().items()})
    return values


def send_metrics_when_due(learner: LearnerState, now: float) -> None:
    """The metrics message every ``learner.metrics_interval_s``, with the update rate since the last one."""
    marks, updates = learner.marks, int(learner.agent.rl_updates)
    if now - marks.t_metrics >= learner.cfg.learner.metrics_interval_s:
        learner.last_update_rate = (updates - marks.updates_at_metrics) / (now - marks.t_metrics)
        marks.stall.report(learner.ledger, now)
        learner.ports.out.metrics(learner_metrics(learner))
        marks.t_metrics, marks.updates_at_metrics = now, updates


def log_final_counts(learner: LearnerState, reason: str) -> None:
    """The run's last line in the learner's log: where it stopped and every count of lost or refused input."""
    ledger = learner.ledger
    log.info("learner: %s at %d env steps, %d updates, weights v%d; checkpoint %s; seq gaps %d, duplicates %d, "
             "rejected %d, over credit %d, implausible seq %d, lapsed grants %d, voided %d, stale %d", reason,
             learner.env_steps, int(learner.agent.rl_updates), learner.version, learner.ckpt_path, ledger.gaps,
             ledger.duplicates, learner.intake.rejects.total, ledger.over_credit, ledger.implausible_seq,
             ledger.lapsed, ledger.voided, learner.schedule.stale)
