"""The learner as a role: ingest actors' transitions, train, publish weights, grant credits.

One thread runs the loop below through its ports (`ports.py`); in a process the Zenoh shell
(`process.py`) wires them to a session, whose threads only enqueue or set flags.

    drain inbox -> strict decode, shape check, credit ledger (seq, credit) -> replay (and PPO rollout)
    SAC / PPO: the updates `spf_core.schedule` says are due (the paper's 1:1 for SAC; epochs for PPO)
    grant credits so actors run at most `credit_window` steps ahead of the updates
    weights every N updates, metrics every second, evaluation every E env steps, checkpoints

What comes in passes `intake` (strict decode, bounds, the pure credit ledger of `credits`); when to
train is `spf_core.schedule` (shared with the single-process loop); every change to the training state
goes through `training` (traced ops); evaluations run in `evaluator`; checkpoints, metrics and the
future fit have modules of their own. This class holds the loop that ties them to the ports and the clock.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from spf_core.checkpoint import save_checkpoint, state_hash
from spf_core.envs import env_dims
from spf_core.runtime import apply_threads
from spf_core.trace import Final
from spf_core.trainer import Trainer
from services.protocol import errors, messages
from services.protocol.policy_sync import weights_message
from services.settings import ServiceConfig

from .bounds import ValueBounds
from .checkpoints import checkpoint_path, positions, recover_from_nonfinite, resume
from .credits import CreditLedger, CreditPolicy
from .evaluator import Evaluator
from .future_fit import FutureFitWatch
from .intake import Intake
from .kept import BestCheckpoint, keep_step_checkpoint, keeping_the_best
from .metrics import learner_metrics, log_final_counts, send_metrics_when_due
from .stall import StallWatch
from .ports import LearnerPorts
from .training import store_batch

log = logging.getLogger("spf.learner")

STOP_GRACE_S = 5.0  # after the stop message, wait this long at most for the actors to leave


@dataclass
class LoopMarks:
    """When the loop last did each periodic thing (RL updates or monotonic seconds)."""

    updates_at_weights: int
    updates_at_ckpt: int
    updates_at_metrics: int
    t_metrics: float
    stall: StallWatch
    t_credits: float = 0.0


class Learner:
    def __init__(self, cfg: ServiceConfig):
        self.cfg = cfg
        self.rc = rc = cfg.agent.resolve()
        apply_threads(rc.train)
        self.run_id = cfg.run_id
        self.obs_dim, self.act_dim = env_dims(rc.train.env_id)
        self.trainer = Trainer(rc, self.obs_dim, self.act_dim, free_running=cfg.learner.free_running)
        self.agent, self.buffer, self.schedule = self.trainer.agent, self.trainer.buffer, self.trainer.schedule
        self.credit_policy = CreditPolicy.for_run(rc, cfg.learner.credit_window, cfg.learner.free_running)
        self.ledger = CreditLedger(first_grant=cfg.learner.first_grant, lease_s=cfg.learner.lease_s,
                                   budget=self.credit_policy.total_steps)
        self.evaluator = Evaluator(rc, self.obs_dim, self.act_dim)
        self.intake = Intake(self.run_id, (self.obs_dim, self.act_dim),
                             ValueBounds(obs=cfg.learner.obs_bound, reward=cfg.learner.reward_bound), self.ledger,
                             seen=self.trainer.stream)
        self.version = 0
        self.rollout_version = -1  # PPO: the weights this epoch's credits must be spent with (Credits.min_version)
        self.future_fit = FutureFitWatch(rc)
        self.stop = threading.Event()
        self.last_update_rate = 0.0
        self.unpublishable = 0  # weights versions refused by the wire's checks
        self.restores = 0  # agent reloads from the checkpoint after repeated non-finite updates
        self.ports: LearnerPorts | None = None  # the outside world, from begin() on
        self.marks: LoopMarks | None = None
        self.ckpt_path = checkpoint_path(cfg)
        self.best = BestCheckpoint(self.ckpt_path.parent, cfg.learner.keep_best)
        if cfg.learner.resume:
            resume(self)

    @property
    def env_steps(self) -> int:
        """Global env steps stored (exact: credits never let the actors exceed the budget)."""
        return self.trainer.env_steps

    # checkpoints
    def checkpoint(self) -> None:
        save_checkpoint(self.ckpt_path, self.agent, self.buffer, positions(self))
        keep_step_checkpoint(self.ckpt_path.parent, self.cfg.learner.keep_checkpoints, self.agent, positions(self))

    # ingestion
    def ingest(self, key: str, payload: bytes, now: float) -> None:
        msg = self.intake.batch(key, payload, now)
        if msg is not None:
            self.store(msg)

    def store(self, msg: messages.TransitionBatch) -> None:
        store_batch(self.trainer, msg)
        self.future_fit.add(msg.header.sender, msg)

    def on_control(self, key: str, payload: bytes) -> None:
        """A stop on ``control`` (under the auth config only the learner's own credential may send one)."""
        msg = self.intake.rejects.decode(key, payload, messages.Control, self.run_id)
        if msg is not None and msg.command == "stop" and not self.stop.is_set():
            log.info("learner: stop requested on control (%s)", msg.reason)
            self.stop.set()

    # training
    def train(self) -> bool:
        """Do the updates the schedule says are due (at most max_updates_per_poll); True if anything changed."""
        before = (self.schedule.pretrained, self.schedule.epoch_start)
        ops = self.trainer.due(self.cfg.learner.max_updates_per_poll, self.ledger.outstanding)
        for op in ops:
            self.trainer.apply(op)
        return bool(ops) or before != (self.schedule.pretrained, self.schedule.epoch_start)

    def credit_limit(self, now: float) -> int:
        return self.credit_policy.limit(pretrained=self.schedule.pretrained, env_steps=self.env_steps,
                                        rl_updates=int(self.agent.rl_updates), epoch_start=self.schedule.epoch_start,
                                        alive=self.ledger.delivering(now))

    # evaluation
    def maybe_evaluate(self, final: bool = False, published: bool = False) -> None:
        """Start the next due evaluation on freshly published weights (one at a time, in a thread);
        ``published``: the latest published version is the agent's current state (after training)."""
        self.evaluator.schedule(self.env_steps, self.schedule.pretrained, final)
        if self.evaluator.ready:
            if not published and self.schedule.pretrained:  # in the warm-up: the initial policy, not sent
                self.publish_weights()
            candidate = self.best.candidate(self.agent, {"env_steps": self.env_steps, "version": self.version})
            self.evaluator.start(self.agent.policy, self.version, keeping_the_best(self.ports.out.eval, candidate))
            self.future_fit.measure(self.agent)

    def finish_evals(self, final: bool = True) -> None:
        """The evaluations still due, all of the final weights finish() published, and (``final``) one at the last
        step (not after an interrupt: off the grid; a resumed run evaluates at its next grid point)."""
        self.maybe_evaluate(final=final, published=True)
        while self.evaluator.pending:
            self.evaluator.join()
            self.maybe_evaluate(published=True)

    # the loop
    @property
    def done(self) -> bool:
        return self.trainer.finished()

    def run(self, ports: LearnerPorts) -> int:
        """Begin, step until the budget is spent or a stop comes, finish."""
        self.begin(ports)
        while not self.stop.is_set() and not self.done:
            self.step()
        self.finish()
        return 0

    def begin(self, ports: LearnerPorts) -> None:
        """Publish the run config (and a resumed run's policy at once) and start the loop's clocks."""
        self.ports = ports
        self.ports.out.run_config(self.cfg.recorded())
        now = ports.clock()
        if self.schedule.pretrained:
            self.publish_policy(now)  # resumed: actors get the restored policy at once
        updates = int(self.agent.rl_updates)
        self.marks = LoopMarks(updates_at_weights=updates, updates_at_ckpt=updates, updates_at_metrics=updates,
                               t_metrics=now, stall=StallWatch(now))
        log.info("learner: run %s, %s-%s on %s, %d env steps", self.run_id, self.rc.algo, self.rc.aux.kind,
                 self.rc.train.env_id, self.rc.train.total_steps)

    def step(self) -> None:
        """One pass of the loop: ingest, train, publish what is due, grant credits, wait if idle. Each part reads
        the clock port when it runs (an update can take seconds: what follows it is timed after it)."""
        inbox, clock = self.ports.inbox, self.ports.clock
        self.intake.apply_alive_events(clock())
        for key, payload in inbox.drain(256):
            self.ingest(key, payload, clock())
        worked = self.train_and_publish()
        self.grant_and_send(clock())
        self.maybe_evaluate()
        send_metrics_when_due(self, clock())
        if not worked:
            item = inbox.get(timeout=0.02)
            if item is not None:
                self.ingest(*item, clock())

    def train_and_publish(self) -> bool:
        """Train what is due, then publish the trace, the weights and a checkpoint when they are due."""
        was_pretrained, updates_before = self.schedule.pretrained, int(self.agent.rl_updates)
        worked = self.train()
        recover_from_nonfinite(self)
        self.ports.out.trace(self.trainer.take_trace())
        updates, marks = int(self.agent.rl_updates), self.marks
        if (self.schedule.pretrained and not was_pretrained) or (self.schedule.on_policy and updates > updates_before) \
                or updates - marks.updates_at_weights >= self.cfg.learner.weights_every:
            self.publish_policy(self.ports.clock())
            marks.updates_at_weights = updates
        if updates - marks.updates_at_ckpt >= self.cfg.learner.checkpoint_every:
            self.checkpoint()
            marks.updates_at_ckpt = updates
        return worked

    def grant_and_send(self, now: float) -> None:
        """New grants go out at once; unchanged ones are repeated every half second (a lost put is harmless)."""
        changed = self.ledger.grant(self.credit_limit(now), now)
        if changed or now - self.marks.t_credits > 0.5:
            self.ports.out.credits(self.ledger.credits(self.ports.out.credit_header, self.rollout_version, now))
            self.marks.t_credits = now

    def finish(self) -> None:
        """Last evaluations, final weights and checkpoint, the final hash in the trace, then stop everyone."""
        self.publish_weights()  # the final weights: the checkpoint's version, and every evaluation left is of it
        self.finish_evals(final=not self.stop.is_set())
        self.checkpoint()
        self.trainer.trace.append(Final(state_hash(self.agent)))
        self.ports.out.trace(self.trainer.take_trace())
        self.ports.out.metrics(learner_metrics(self))
        reason = "interrupted" if self.stop.is_set() else "step budget reached"
        self.stop.set()  # our own stop, heard back on control, is not a request
        self.ports.out.stop(reason)
        actors = self.ports.actors
        if not actors.wait_gone(lambda key: True, STOP_GRACE_S):  # they left: the stop got out
            log.warning("learner: actors %s still up %.0f s after the stop", sorted(actors.up()), STOP_GRACE_S)
        log_final_counts(self, reason)

    # publishing
    def publish_weights(self) -> None:
        """Publish the next weights version; weights that fail the wire's checks (NaN) are refused, not sent."""
        try:
            msg = weights_message(self.agent, self.ports.out.stamp("weights"), self.version + 1, self.env_steps)
        except errors.WireError as error:
            self.unpublishable += 1
            log.error("learner: not publishing weights v%d: %s", self.version + 1, error)
            return
        self.version += 1
        self.schedule.published(self.version, int(self.agent.rl_updates))
        self.ports.out.weights(msg)

    def publish_policy(self, now: float) -> None:
        """Weights after pre-training or an RL update (evaluations republish without one)."""
        self.publish_weights()
        if self.schedule.on_policy:
            self.rollout_version = self.version
            # A PPO grant is spent only with these weights: the wait for them is not sitting on credit.
            self.ledger.restart_leases(now)
