"""The actor process: step one env with the latest weights, send what the learner's credits allow.

The decisions (what may be stepped and sent, when to wait, which weights to take, how to resync
with a new learner) are `credits.CreditState`'s; this module holds it under a lock shared with
Zenoh's callback thread and wires it to the env and the bus. Until the first weights arrive the
actor samples uniformly in [-1, 1] (the warm-up policy, version -1).
"""
from __future__ import annotations

import logging
import threading
import time

import numpy as np
import torch

from spf_core.agent import make_policy
from spf_core.envs import EnvRunner, Step, env_dims, step_columns, uniform_policy
from services.exit_codes import ExitCode

from services.protocol import bus, wire
from services.protocol.policy_sync import WeightsMismatch, check_weights, copy_weights, policy_shapes
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .credits import CreditState

log = logging.getLogger("spf.actor")

FIRST_WEIGHTS_WAIT_S = 0.2   # wait this long for the grant's weights to arrive by themselves ...
FETCH_WEIGHTS_AFTER_S = 1.0  # ... and after this long without them, ask the learner's queryable (a lost put)


class Actor:
    def __init__(self, cfg: ServiceConfig):
        torch.set_num_threads(1)
        self.cfg = cfg
        self.run_cfg = cfg.agent.resolve()
        self.run_id, self.id = cfg.run_id, wire.validate_id(cfg.actor_id(), "actor id")
        self.seed = cfg.actor_seed(self.id)
        self.obs_dim, self.act_dim = env_dims(self.run_cfg.train.env_id)
        self.policy = make_policy(self.run_cfg, self.obs_dim, self.act_dim).eval()
        self.random_policy = uniform_policy(np.random.default_rng(self.seed), self.act_dim)
        torch.manual_seed(self.seed)
        self.rejects = wire.RejectCounter(log)
        self.credits = CreditState()
        self.changed = threading.Condition()  # guards `credits`; notified on every grant, loss of learner, stop
        self.stop = threading.Event()
        self.weights = WeightsSlot(policy_shapes(self.policy), self.obs_dim, self.act_dim)
        self.messages_sent = 0

    @property
    def version(self) -> int:
        return self.credits.version

    @property
    def sent_steps(self) -> int:
        return self.credits.sent_steps

    # bus callbacks (Zenoh's thread: keep them short)
    def on_credits(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, wire.Credits, self.run_id)
        if msg is None or msg.actor != self.id:
            return
        with self.changed:
            new_learner = self.credits.on_credits(msg)
            self.changed.notify_all()
        if new_learner:
            log.warning("actor %s: a new learner took over (its credit seq restarted); resyncing", self.id)

    def on_weights(self, key: str, payload: bytes) -> None:
        """Every weights message is checked as it arrives (so each bad one is counted); the newest good one waits."""
        msg = self.rejects.decode(key, payload, wire.Weights, self.run_id)
        if msg is None:
            return
        try:
            self.weights.offer(msg)
        except WeightsMismatch as exc:
            self.rejects.count(wire.WireError("shape", str(exc)), key)

    def on_learner_alive(self, key: str, alive: bool) -> None:
        if not alive:
            log.warning("actor %s: the learner is gone; pausing until a learner grants credit again", self.id)
            with self.changed:
                self.credits.learner_gone()
                self.changed.notify_all()

    def on_control(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, wire.Control, self.run_id)
        if msg is not None and msg.command == "stop":
            log.info("actor %s: stop requested (%s)", self.id, msg.reason)
            self.on_stop_signal()

    def on_stop_signal(self) -> None:
        self.stop.set()
        with self.changed:
            self.changed.notify_all()

    # weights
    def apply_latest_weights(self) -> None:
        msg = self.weights.take()
        if msg is None:
            return
        with self.changed:
            if not self.credits.accepts_weights(msg.version):
                return
        copy_weights(self.policy, msg)  # checked on arrival (on_weights)
        with self.changed:
            self.credits.adopt_weights(msg.version)

    def await_weights(self, session, since: float) -> None:
        """Wait briefly for the grant's weights; after a while, ask the learner's queryable (a lost put)."""
        if not self.weights.wait(FIRST_WEIGHTS_WAIT_S) and time.monotonic() - since > FETCH_WEIGHTS_AFTER_S:
            latest = bus.fetch_latest(session, wire.weights_key(self.run_id), timeout=1.0)
            if latest is not None:
                self.on_weights(wire.weights_key(self.run_id), latest)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, float]:
        if self.version < 0:
            return self.random_policy(obs)
        a, logp = self.policy.act(obs)
        return a, float(logp)

    # main loop
    def run(self) -> int:
        stop_on_signals(self.on_stop_signal)  # docker stop / Ctrl-C: finish the step, leave cleanly
        with bus.session_for(self.cfg.bus) as session:
            return self._run(session)

    def _run(self, session) -> int:
        run, me = self.run_id, self.id
        subs = [bus.subscribe(session, wire.credits_key(run, me), self.on_credits),
                bus.subscribe(session, wire.weights_key(run), self.on_weights),
                bus.subscribe(session, wire.control_key(run), self.on_control),
                bus.watch_alive(session, wire.alive_key(run, "learner", "learner"), self.on_learner_alive)]
        token = bus.declare_alive(session, wire.alive_key(run, "actor", me))
        try:
            latest = bus.fetch_latest(session, wire.weights_key(run), timeout=2.0)
            if latest is not None:
                self.on_weights(wire.weights_key(run), latest)
            if not self.wait_first_credit():
                if self.stop.is_set():
                    return 0
                log.error("actor %s: no learner granted credit within %.0f s on run %s", me,
                          self.cfg.actor.first_credit_timeout_s, run)
                return ExitCode.NO_CREDIT
            with self.changed:
                first_seq = self.credits.start()
            self.collect(session, first_seq)
        finally:
            token.undeclare()
            for sub in subs:
                sub.undeclare()
        return 0

    def wait_first_credit(self) -> bool:
        deadline = time.monotonic() + self.cfg.actor.first_credit_timeout_s
        with self.changed:
            return self.changed.wait_for(lambda: self.credits.has_grant or self.stop.is_set(),
                                         timeout=max(deadline - time.monotonic(), 0.0)) and not self.stop.is_set()

    def collect(self, session, first_seq: int) -> None:
        """Step the env and send batches until stopped, as the credit state allows."""
        run, me = self.run_id, self.id
        sender = BatchSender(self, bus.data_publisher(session, wire.transitions_key(run, me)), first_seq)
        episodes = bus.data_publisher(session, wire.episodes_key(run, me))
        stamp_ep = wire.Stamper(run, me)
        metrics = ActorMetrics(self, bus.data_publisher(session, wire.metrics_key(run, f"actor-{me}")))
        runner = EnvRunner(self.run_cfg.train.env_id, self.seed)
        waiting_since = time.monotonic()
        try:
            while not self.stop.is_set():
                if self.resync_if_new_learner():  # continue at the new learner's seq: what it never got is lost,
                    sender.stamp = wire.Stamper(run, me, start_seq=self.credits.grant.received_seq + 1)  # not a gap
                if self.weights.pending and sender.rows:
                    sender.flush(runner.steps)  # a batch is collected by one policy version (PPO's staleness check)
                self.apply_latest_weights()
                with self.changed:
                    buffered = len(sender.rows)
                    ready = self.credits.holds_required_weights
                    step = self.credits.may_step(buffered)
                    out_of_credit = self.credits.out_of_credit(buffered)
                if ready:
                    waiting_since = time.monotonic()
                if step:
                    s = runner.step(self.act)
                    sender.rows.append(s)
                    if s.episode_return is not None:
                        episodes.put(wire.encode(wire.Episode(stamp_ep(), ret=s.episode_return, length=s.episode_length,
                                                              policy_version=self.version, env_steps=runner.steps)))
                with self.changed:
                    send = self.credits.should_send(len(sender.rows), self.cfg.actor.batch)
                if send:
                    sender.flush(runner.steps)
                elif out_of_credit:
                    self.wait_for_credit()
                elif not ready:
                    self.await_weights(session, waiting_since)
                metrics.maybe_send(runner.steps)
        finally:
            metrics.maybe_send(runner.steps, final=True)  # its own count of what it sent, for the recording
            runner.close()
            log.info("actor %s: stopped after %d env steps, %d sent", me, runner.steps, self.sent_steps)

    def resync_if_new_learner(self) -> bool:
        """True if a new learner took over: its counts of our steps and seqs are the truth from now on."""
        with self.changed:
            lost = self.credits.resync()
            held = self.credits.sent_steps
            seq = self.credits.grant.received_seq if self.credits.grant is not None else -1
        if lost is not None:
            log.info("actor %s: learner (re)joined holding %d of our steps up to seq %d; %d sent steps lost",
                     self.id, held, seq, lost)
        return lost is not None

    def wait_for_credit(self, timeout: float = 0.2) -> None:
        with self.changed:
            sent = self.credits.sent_steps
            self.changed.wait_for(lambda: self.credits.granted > sent or self.stop.is_set(), timeout=timeout)

    def batch_message(self, header: wire.Header, rows: list[Step], first_step: int) -> wire.TransitionBatch:
        cols = step_columns(rows, with_logp=self.run_cfg.algo == "ppo")
        return wire.TransitionBatch(header, policy_version=self.version, first_step=first_step, **cols)


class WeightsSlot:
    """The newest weights that passed the shape check and wait for the loop to copy them (Zenoh's thread offers)."""

    def __init__(self, shapes: dict[str, tuple[int, ...]], obs_dim: int, act_dim: int):
        self.shapes, self.obs_dim, self.act_dim = shapes, obs_dim, act_dim
        self._lock = threading.Lock()
        self._latest: wire.Weights | None = None
        self._arrived = threading.Event()

    def offer(self, msg: wire.Weights) -> None:
        """Keep ``msg`` if it fits this policy and is newer than what waits; raise WeightsMismatch if it does not fit."""
        check_weights(self.shapes, msg, self.obs_dim, self.act_dim)
        with self._lock:
            if self._latest is None or msg.version > self._latest.version:
                self._latest = msg
                self._arrived.set()

    @property
    def pending(self) -> bool:
        with self._lock:
            return self._latest is not None

    def take(self) -> wire.Weights | None:
        with self._lock:
            msg, self._latest = self._latest, None
            self._arrived.clear()
        return msg

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for weights to be waiting; True if some are."""
        return self._arrived.wait(timeout)


class BatchSender:
    """The actor's transition batches: the rows collected since the last send, and their seq stamps."""

    def __init__(self, actor: Actor, publisher, first_seq: int):
        self.actor, self.publisher = actor, publisher
        self.stamp = wire.Stamper(actor.run_id, actor.id, start_seq=first_seq)
        self.rows: list[Step] = []

    def flush(self, runner_steps: int) -> None:
        rows = self.rows
        self.publisher.put(wire.encode(self.actor.batch_message(self.stamp(), rows, runner_steps - len(rows))))
        with self.actor.changed:
            self.actor.credits.sent(len(rows))
        self.actor.messages_sent += 1
        self.rows = []


class ActorMetrics:
    """Once a second: env steps, sent steps, steps/s, policy version, rejections (best effort is not enough:
    metrics go RELIABLE like every data stream)."""

    def __init__(self, actor: Actor, publisher):
        self.actor, self.publisher = actor, publisher
        self.stamp = wire.Stamper(actor.run_id, actor.id)
        self.t_last, self.steps_at_last = time.monotonic(), 0

    def maybe_send(self, env_steps: int, final: bool = False) -> None:
        now = time.monotonic()
        if now - self.t_last < 1.0 and not final:
            return
        a = self.actor
        rate = (env_steps - self.steps_at_last) / max(now - self.t_last, 1e-6)
        self.publisher.put(wire.encode(wire.Metrics(self.stamp(), values={
            "env_steps": env_steps, "sent_steps": a.sent_steps, "steps_per_s": rate,
            "policy_version": a.version, "rejected": a.rejects.total})))
        self.t_last, self.steps_at_last = now, env_steps
