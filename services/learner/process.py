"""The learner process: ingest actors' transitions, train, publish weights, grant credits.

One thread runs the loop below; Zenoh's threads only enqueue (bus.Inbox) or set flags.

    drain inbox -> strict decode, shape check, credit ledger (seq, credit) -> replay (and PPO rollout)
    SAC / PPO: the updates `spf_core.schedule` says are due (the paper's 1:1 for SAC; epochs for PPO)
    grant credits so actors run at most `credit_window` steps ahead of the updates
    weights every N updates, metrics every second, evaluation every E env steps, checkpoints

The decisions about credit live in `credits` (a pure ledger), when to train in
`spf_core.schedule` (shared with the single-process loop), every change to the training state in
`training` (traced ops), evaluations in `evaluator`, the publishers in `outbox`; this module wires
them to the bus and the clock.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spf_core.checkpoint import load_checkpoint, restore, save_checkpoint, state_hash
from spf_core.envs import env_dims
from spf_core.prediction_quality import FUTURE_TAIL, RecentEpisodes, horizon_for, predictor_fit
from spf_core.runtime import apply_threads
from spf_core.schedule import Aux, Op, Ppo, Pretrain, Sac, TrainingSchedule
from services.protocol import bus, errors, keys, messages, refusals
from services.protocol.policy_sync import weights_message
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .bounds import ValueBounds
from .credits import Admission, CreditLedger, CreditPolicy
from .evaluator import Evaluator
from .outbox import Outbox
from .training import TrainingCore

log = logging.getLogger("spf.learner")

STOP_GRACE_S = 5.0  # after the stop message, wait this long at most for the actors to leave


@dataclass
class LoopMarks:
    """When the loop last did each periodic thing (RL updates or monotonic seconds)."""

    updates_at_weights: int
    updates_at_ckpt: int
    updates_at_metrics: int
    t_metrics: float
    t_credits: float = 0.0


class Learner:
    def __init__(self, cfg: ServiceConfig):
        self.cfg = cfg
        self.rc = rc = cfg.agent.resolve()
        apply_threads(rc.train)
        self.run_id = cfg.run_id
        self.obs_dim, self.act_dim = env_dims(rc.train.env_id)
        self.core = TrainingCore(rc, self.obs_dim, self.act_dim)
        self.agent, self.buffer = self.core.agent, self.core.buffer
        self.credit_policy = CreditPolicy(
            total_steps=rc.train.total_steps, warmup=min(rc.train.warmup_steps, rc.train.total_steps), algo=rc.algo,
            utd=rc.sac.utd, credit_window=cfg.learner.credit_window, free_running=cfg.learner.free_running,
            rollout_steps=rc.ppo.rollout_steps)
        self.ledger = CreditLedger(first_grant=cfg.learner.first_grant, lease_s=cfg.learner.lease_s,
                                   budget=self.credit_policy.total_steps)
        self.schedule = TrainingSchedule.for_run(rc, free_running=cfg.learner.free_running)
        self.evaluator = Evaluator(rc, self.obs_dim, self.act_dim, next_at=rc.train.eval_interval)
        self.rejects = refusals.RejectCounter(log)
        self.bounds = ValueBounds(obs=cfg.learner.obs_bound, reward=cfg.learner.reward_bound)
        self.version = 0
        self.rollout_version = -1  # PPO: the weights this epoch's credits must be spent with (Credits.min_version)
        self.recent_episodes = RecentEpisodes(keep=4)  # for measuring how well SPF predicts the real future
        self.future_fit: dict[str, float] = {}
        self.stop = threading.Event()
        self.last_update_rate = 0.0
        self.unpublishable = 0  # weights versions refused by the wire's checks
        self.restores = 0  # agent reloads from the checkpoint after repeated non-finite updates
        self.out: Outbox | None = None  # the bus side, while run() holds a session
        self.marks: LoopMarks | None = None
        self.actors_up: bus.Presence | None = None
        self._alive_lock = threading.Lock()
        self._alive_events: list[tuple[str, bool]] = []
        ckpt_dir = Path(cfg.learner.checkpoint_dir)
        self.ckpt_path = (ckpt_dir / self.run_id if cfg.learner.checkpoint_per_run else ckpt_dir) / "latest.pt"
        if cfg.learner.resume:
            self.resume()

    @property
    def env_steps(self) -> int:
        """Global env steps received (exact: credits never let the actors exceed the budget)."""
        return self.ledger.env_steps

    # checkpoints
    def resume(self) -> None:
        if not self.ckpt_path.exists():
            log.warning("learner: --resume but no checkpoint at %s; starting fresh", self.ckpt_path)
            return
        extra = restore(self.agent, load_checkpoint(self.ckpt_path), self.buffer)
        self.version = int(extra["version"])
        self.schedule.restore(extra)
        self.evaluator.next_at = int(extra["next_eval"])
        books = {}
        for actor, (stream, received, next_seq) in extra["actors"].items():
            self.core.streams[actor] = int(stream)
            books[actor] = (int(received), int(next_seq))
        self.ledger.restore(int(extra["env_steps"]), books)
        self.core.trace.append(["resumed", state_hash(self.agent)])  # a reproduction of this recording stops here
        log.info("learner: resumed %s at %d env steps, %d updates, weights v%d", self.ckpt_path, self.env_steps,
                 int(self.agent.rl_updates), self.version)

    def checkpoint(self) -> None:
        extra = {"env_steps": self.env_steps, "version": self.version, **self.schedule.position(),
                 "next_eval": self.evaluator.next_at,
                 "actors": {a: [self.core.stream(a), received, next_seq]
                            for a, (received, next_seq) in self.ledger.positions().items()}}
        save_checkpoint(self.ckpt_path, self.agent, self.buffer, extra)

    # ingestion
    def ingest(self, key: str, payload: bytes) -> None:
        """Admit one transition batch, or refuse and count it (a bad key, payload, shape or value)."""
        msg = self.rejects.decode(key, payload, messages.TransitionBatch, self.run_id)
        if msg is None:
            return
        _, _, actor = keys.parse_key(key)  # decode checked the key
        if msg.header.sender == actor:
            try:
                self.check_values(msg)
            except errors.WireError as error:
                self.rejects.count(error, key)
                return
            self.core.stream(actor)  # replay stream numbers follow the order actors are first seen
        if self.ledger.admit(actor, msg, time.monotonic()) is Admission.ACCEPTED:
            self.store(msg)

    def check_values(self, msg: messages.TransitionBatch) -> None:
        if msg.obs.shape[1] != self.obs_dim or msg.act.shape[1] != self.act_dim:
            raise errors.WireError("shape", f"transitions of obs dim {msg.obs.shape[1]} / act dim {msg.act.shape[1]}, "
                                          f"env has {self.obs_dim} / {self.act_dim}")
        self.bounds.check(msg)

    def store(self, msg: messages.TransitionBatch) -> None:
        self.core.store(msg)
        if self.rc.aux.kind == "spf":
            self.recent_episodes.add(msg.header.sender, msg.obs, msg.act, msg.next_obs, msg.terminated, msg.truncated,
                                     msg.episode)
        if self.rc.algo == "ppo" and self.pretrained:
            self.schedule.collected(msg, int(self.agent.rl_updates))

    def on_control(self, key: str, payload: bytes) -> None:
        """A stop on ``control`` (under the auth config only the learner's own credential may send one)."""
        msg = self.rejects.decode(key, payload, messages.Control, self.run_id)
        if msg is not None and msg.command == "stop" and not self.stop.is_set():
            log.info("learner: stop requested on control (%s)", msg.reason)
            self.stop.set()

    def on_alive(self, key: str, alive: bool) -> None:
        with self._alive_lock:
            self._alive_events.append((key, alive))

    def apply_alive_events(self) -> None:
        with self._alive_lock:
            events, self._alive_events = self._alive_events, []
        for key, alive in events:
            try:
                actor = keys.alive_id(key, keys.ACTOR_ROLE)
            except errors.WireError as error:  # a token such as alive/actor/1-$* names no actor
                self.rejects.count(error, key)
                continue
            self.core.stream(actor)
            self.ledger.set_alive(actor, alive, time.monotonic())
            if alive:
                log.info("learner: actor %s up", actor)
            else:  # its unused credit is void, so it is re-granted to the living
                log.info("learner: actor %s gone (%d steps received)", actor, self.ledger.actors[actor].received)

    # training
    @property
    def pretrained(self) -> bool:
        return self.schedule.pretrained

    def train(self) -> bool:
        """Do the updates the schedule says are due (at most max_updates_per_poll); True if anything changed."""
        before = (self.schedule.pretrained, self.schedule.epoch_start)
        ops = self.schedule.due(self.env_steps, int(self.agent.rl_updates), len(self.buffer),
                                self.cfg.learner.max_updates_per_poll, self.ledger.outstanding)
        for op in ops:
            self.do(op)
        return bool(ops) or before != (self.schedule.pretrained, self.schedule.epoch_start)

    def do(self, op: Op) -> None:
        match op:
            case Pretrain(n):
                self.core.pretrain(n)
            case Sac(n):
                self.core.sac(n)
            case Aux(n, recent):
                self.core.aux(n, recent=recent)
            case Ppo(batches):
                self.core.ppo(batches)

    def recover_from_nonfinite(self) -> None:
        """After max_nonfinite_skips updates in a row were skipped as non-finite, reload the last checkpoint's agent."""
        if self.core.consecutive_nonfinite < self.cfg.learner.max_nonfinite_skips:
            return
        self.core.consecutive_nonfinite = 0
        if not self.ckpt_path.exists():
            log.error("learner: %d updates in a row were non-finite and skipped; no checkpoint to restore yet",
                      self.cfg.learner.max_nonfinite_skips)
            return
        restore(self.agent, load_checkpoint(self.ckpt_path))  # the agent only: the replay data stays
        self.restores += 1
        self.core.trace.append(["restore", state_hash(self.agent)])
        log.error("learner: %d updates in a row were non-finite and skipped; restored the agent of %s (%d updates)",
                  self.cfg.learner.max_nonfinite_skips, self.ckpt_path, int(self.agent.rl_updates))

    def credit_limit(self) -> int:
        return self.credit_policy.limit(pretrained=self.pretrained, env_steps=self.env_steps,
                                        rl_updates=int(self.agent.rl_updates), epoch_start=self.schedule.epoch_start,
                                        alive=self.ledger.delivering(time.monotonic()))

    # evaluation
    def maybe_evaluate(self, final: bool = False) -> None:
        """Start the next due evaluation on freshly published weights (one at a time, in a thread)."""
        self.evaluator.schedule(self.env_steps, self.pretrained, final)
        if self.evaluator.ready:
            self.publish_weights()
            self.evaluator.start(self.agent.policy, self.version, self.out.eval)
            self.measure_future_fit()

    def measure_future_fit(self) -> None:
        """SPF's prediction vs the empirical discounted DTFT of the last completed episodes (read-only)."""
        if self.rc.aux.kind != "spf" or not self.recent_episodes.completed:
            return
        fit = predictor_fit(self.agent.aux, self.recent_episodes.completed, self.rc.aux.edge_rows,
                            normalize=self.agent.obs_norm if self.rc.algo == "ppo" and self.rc.ppo.obs_norm else None)
        if fit is not None:
            self.future_fit = fit.metrics()
        elif not self.future_fit or "future_needs_steps" in self.future_fit:
            self.future_fit = self.future_fit_unavailable()

    def future_fit_unavailable(self) -> dict[str, float]:
        """Why the future-fit metrics are missing, once in the log and on the metrics stream (spf up's table)."""
        needs = horizon_for(self.rc.aux.gamma, FUTURE_TAIL)
        longest = max(len(ep.next_obs) for ep in self.recent_episodes.completed)
        if not self.future_fit:
            log.info("learner: spf vs future not measured: no episode long enough (a state needs %d steps after it "
                     "at gamma %g for 95%% of its discounted future; the longest episode so far has %d, and only "
                     "terminated episodes count whole)", needs, self.rc.aux.gamma, longest)
        return {"future_needs_steps": float(needs), "future_longest_episode": float(longest)}

    def finish_evals(self, final: bool = True) -> None:
        """The evaluations still due, and (``final``) one at the last step: not after an interrupt, whose
        step is off the evaluation grid (a resumed run evaluates there anyway at its next grid point)."""
        self.maybe_evaluate(final=final)
        while self.evaluator.pending:
            self.evaluator.join()
            self.maybe_evaluate()

    # the loop
    @property
    def done(self) -> bool:
        if self.env_steps < self.rc.train.total_steps:
            return False
        if self.rc.algo == "sac":
            return self.cfg.learner.free_running or \
                self.schedule.sac_updates_due(self.env_steps, int(self.agent.rl_updates), len(self.buffer)) <= 0
        return not self.schedule.rollout

    def run(self) -> int:
        stop_on_signals(self.stop.set)
        with bus.session_for(self.cfg.bus) as session:
            return self._run(session)

    def _run(self, session) -> int:
        inbox = bus.Inbox(session, keys.transitions_wildcard(self.run_id), capacity=8192)
        self.actors_up = bus.Presence(session, keys.alive_wildcard(self.run_id, keys.ACTOR_ROLE), self.on_alive)
        control = bus.subscribe(session, keys.control_key(self.run_id), self.on_control)
        token = bus.declare_alive(session, keys.alive_key(self.run_id, *keys.LEARNER))
        self.out = Outbox(session, self.run_id)
        try:
            self.out.run_config(self.cfg.recorded())
            if self.pretrained:
                self.publish_policy()  # resumed: actors get the restored policy at once
            updates = int(self.agent.rl_updates)
            self.marks = LoopMarks(updates_at_weights=updates, updates_at_ckpt=updates, updates_at_metrics=updates,
                                   t_metrics=time.monotonic())
            log.info("learner: run %s, %s-%s on %s, %d env steps", self.run_id, self.rc.algo, self.rc.aux.kind,
                     self.rc.train.env_id, self.rc.train.total_steps)
            while not self.stop.is_set() and not self.done:
                self.step(inbox)
            self.finish(inbox)
        finally:
            inbox.close()
            control.undeclare()
            self.actors_up.close()
            self.out.close()
            token.undeclare()
        return 0

    def step(self, inbox: bus.Inbox) -> None:
        """One pass of the loop: ingest, train, publish what is due, grant credits, wait if idle."""
        self.apply_alive_events()
        for key, payload in inbox.drain(256):
            self.ingest(key, payload)
        worked = self.train_and_publish()
        self.grant_and_send(time.monotonic())
        self.maybe_evaluate()
        self.maybe_send_metrics(inbox)
        if not worked:
            item = inbox.get(timeout=0.02)
            if item is not None:
                self.ingest(*item)

    def train_and_publish(self) -> bool:
        """Train what is due, then publish the trace, the weights and a checkpoint when they are due."""
        was_pretrained, updates_before = self.pretrained, int(self.agent.rl_updates)
        worked = self.train()
        self.recover_from_nonfinite()
        self.out.trace(self.core.take_trace())
        updates, marks = int(self.agent.rl_updates), self.marks
        if (self.pretrained and not was_pretrained) or (self.rc.algo == "ppo" and updates > updates_before) or \
                updates - marks.updates_at_weights >= self.cfg.learner.weights_every:
            self.publish_policy()
            marks.updates_at_weights = updates
        if updates - marks.updates_at_ckpt >= self.cfg.learner.checkpoint_every:
            self.checkpoint()
            marks.updates_at_ckpt = updates
        return worked

    def grant_and_send(self, now: float) -> None:
        """New grants go out at once; unchanged ones are repeated every half second (a lost put is harmless)."""
        changed = self.ledger.grant(self.credit_limit(), now)
        if changed or now - self.marks.t_credits > 0.5:
            self.out.credits(self.ledger.credits(self.out.credit_header, self.rollout_version))
            self.marks.t_credits = now

    def maybe_send_metrics(self, inbox: bus.Inbox) -> None:
        now, marks, updates = time.monotonic(), self.marks, int(self.agent.rl_updates)
        if now - marks.t_metrics >= self.cfg.learner.metrics_interval_s:
            self.last_update_rate = (updates - marks.updates_at_metrics) / (now - marks.t_metrics)
            self.out.metrics(self.metric_values(self.last_update_rate, inbox))
            marks.t_metrics, marks.updates_at_metrics = now, updates

    def finish(self, inbox: bus.Inbox) -> None:
        """Last evaluations, final weights and checkpoint, the final hash in the trace, then stop everyone."""
        self.finish_evals(final=not self.stop.is_set())
        self.publish_weights()
        self.checkpoint()
        self.core.trace.append(["final", state_hash(self.agent)])
        self.out.trace(self.core.take_trace())
        self.out.metrics(self.metric_values(self.last_update_rate, inbox))
        reason = "interrupted" if self.stop.is_set() else "step budget reached"
        self.stop.set()  # our own stop, heard back on control, is not a request
        self.out.stop(reason)
        if not self.actors_up.wait_gone(lambda key: True, STOP_GRACE_S):  # they left: the stop got out
            log.warning("learner: actors %s still up %.0f s after the stop", sorted(self.actors_up.up()), STOP_GRACE_S)
        log.info("learner: %s at %d env steps, %d updates; checkpoint %s; seq gaps %d, duplicates %d, "
                 "rejected %d, over credit %d, implausible seq %d, lapsed grants %d, stale %d", reason, self.env_steps,
                 int(self.agent.rl_updates), self.ckpt_path, self.ledger.gaps, self.ledger.duplicates,
                 self.rejects.total, self.ledger.over_credit, self.ledger.implausible_seq, self.ledger.lapsed,
                 self.schedule.stale)

    # publishing
    def publish_weights(self) -> None:
        """Publish the next weights version; weights that fail the wire's checks (NaN) are refused, not sent."""
        try:
            msg = weights_message(self.agent, self.out.stamp("weights"), self.version + 1, self.env_steps)
        except errors.WireError as error:
            self.unpublishable += 1
            log.error("learner: not publishing weights v%d: %s", self.version + 1, error)
            return
        self.version += 1
        self.schedule.published(self.version, int(self.agent.rl_updates))
        self.out.weights(msg)

    def publish_policy(self) -> None:
        """Weights after pre-training or an RL update (evaluations republish without one)."""
        self.publish_weights()
        if self.rc.algo == "ppo":
            self.rollout_version = self.version
            # A PPO grant is spent only with these weights: the wait for them is not sitting on credit.
            self.ledger.restart_leases(time.monotonic())

    def metric_values(self, updates_per_s: float, inbox: bus.Inbox) -> dict[str, float]:
        values: dict[str, float] = {k: float(v) for k, v in self.core.metrics.items() if np.isfinite(v)}
        values.update(self.evaluator.metrics())
        values.update(self.future_fit)
        ledger = self.ledger
        values.update({"env_steps": self.env_steps, "rl_updates": int(self.agent.rl_updates),
                       "aux_updates": int(self.agent.aux.updates), "updates_per_s": updates_per_s,
                       "policy_version": self.version, "replay_size": len(self.buffer), "inbox": inbox.qsize(),
                       "inbox_dropped": inbox.dropped, "gaps": ledger.gaps, "duplicates": ledger.duplicates,
                       "over_credit": ledger.over_credit, "over_credit_steps": ledger.over_credit_steps,
                       "stale": self.schedule.stale, "wrong_sender": ledger.wrong_sender,
                       "implausible_seq": ledger.implausible_seq, "lapsed": ledger.lapsed,
                       "actors_alive": ledger.alive, "nonfinite_updates": self.core.nonfinite_updates,
                       "restores": self.restores, "weights_refused": self.unpublishable})
        values.update({f"rejected_{k}": v for k, v in self.rejects.counts().items()})
        return values
