"""The actor process: step one env with the latest weights, send what the learner's credits allow.

Flow control: the learner grants a cumulative number of env steps per actor (`Credits`); the
actor never steps beyond it, so a slow or dead learner makes actors pause instead of filling
Zenoh's queues (a BLOCKed put that cannot progress for seconds closes the link). Until the first
weights arrive the actor samples uniformly in [-1, 1] (the warm-up policy, version -1).
A grant may name the weights it is for (`Credits.min_version`, PPO): the actor then waits for
those weights before it spends the grant, so every rollout is collected by the epoch's policy.

A restarted actor with the same id continues the learner's count: its first credit says how many
steps and which sequence number the learner already has from this id.
"""
from __future__ import annotations

import logging
import signal
import threading
import time

import numpy as np
import torch

from spf_core.agent import make_policy
from spf_core.envs import EnvRunner, Step, env_dims, uniform_policy

from . import bus, wire
from .policy_sync import WeightsMismatch, check_weights, copy_weights, policy_shapes
from .settings import ServiceConfig

log = logging.getLogger("spf.actor")


class CreditState:
    """The latest grant from the learner, shared between Zenoh's callback thread and the loop.

    Grants only grow while one learner lives. When the learner's liveliness token goes away,
    `learner_gone` voids the grant: a restarted (resumed) learner knows less than the old one did,
    so the actor waits for its first grant and adopts its counts (`epoch` tells the loop to resync).
    A replacement that comes up while a hung learner's token still stands is never seen to go
    (Zenoh merges the tokens of one key), so its first grant also counts as the old one going: a
    learner's credit seqs only grow, and a new learner's start again from 0.
    """

    def __init__(self) -> None:
        self.changed = threading.Condition()
        self.granted = -1
        self.received_steps = 0
        self.received_seq = -1
        self.min_version = -1
        self.last_seq = -1
        self.epoch = 0

    def from_new_learner(self, msg: wire.Credits) -> bool:
        with self.changed:
            return msg.header.seq < self.last_seq

    def update(self, msg: wire.Credits) -> None:
        with self.changed:
            if msg.header.seq < self.last_seq:
                self._void()
            self.last_seq = msg.header.seq
            if msg.granted >= self.granted:
                self.granted, self.received_steps, self.received_seq = msg.granted, msg.received_steps, msg.received_seq
                self.min_version = msg.min_version
                self.changed.notify_all()

    def learner_gone(self) -> None:
        with self.changed:
            self._void()

    def _void(self) -> None:
        self.granted, self.min_version, self.last_seq = -1, -1, -1
        self.epoch += 1
        self.changed.notify_all()

    def wait_for_more(self, sent: int, timeout: float) -> int:
        with self.changed:
            if self.granted <= sent:
                self.changed.wait(timeout)
            return self.granted


class Actor:
    def __init__(self, cfg: ServiceConfig):
        torch.set_num_threads(1)
        self.cfg = cfg
        self.run_cfg = cfg.agent.resolve()
        self.run_id, self.id = cfg.run_id, wire.validate_id(cfg.actor_id(), "actor id")
        self.seed = cfg.actor_seed(self.id)
        self.obs_dim, self.act_dim = env_dims(self.run_cfg.train.env_id)
        self.policy = make_policy(self.run_cfg, self.obs_dim, self.act_dim).eval()
        self.version = -1
        self._any_version = False
        self.random_policy = uniform_policy(np.random.default_rng(self.seed), self.act_dim)
        torch.manual_seed(self.seed)
        self.rejects = wire.RejectCounter(log)
        self.credits = CreditState()
        self.stop = threading.Event()
        self._latest_weights: wire.Weights | None = None
        self.policy_shapes = policy_shapes(self.policy)
        self._weights_lock = threading.Lock()
        self._weights_arrived = threading.Event()
        self.sent_steps = 0
        self.messages_sent = 0

    # ---- bus callbacks (Zenoh's thread: keep them short) ---------------------------------
    def on_credits(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, wire.Credits, self.run_id)
        if msg is None or msg.actor != self.id:
            return
        if self.credits.from_new_learner(msg):
            log.warning("actor %s: a new learner took over (its credit seq restarted); resyncing", self.id)
            self._any_version = True  # its weight versions restart from its checkpoint too
        self.credits.update(msg)

    def on_weights(self, key: str, payload: bytes) -> None:
        """Every weights message is checked as it arrives (so each bad one is counted); the newest good one waits."""
        msg = self.rejects.decode(key, payload, wire.Weights, self.run_id)
        if msg is None:
            return
        try:
            check_weights(self.policy_shapes, msg, self.obs_dim, self.act_dim)
        except WeightsMismatch as exc:
            self.rejects.count(wire.WireError("shape", str(exc)), key)
            return
        with self._weights_lock:
            if self._latest_weights is None or msg.version > self._latest_weights.version:
                self._latest_weights = msg
        self._weights_arrived.set()

    def on_learner_alive(self, key: str, alive: bool) -> None:
        if not alive:
            log.warning("actor %s: the learner is gone; pausing until a learner grants credit again", self.id)
            self._any_version = True  # a resumed learner restarts from its checkpoint's (lower) version
            self.credits.learner_gone()

    def on_control(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, wire.Control, self.run_id)
        if msg is not None and msg.command == "stop":
            log.info("actor %s: stop requested (%s)", self.id, msg.reason)
            self.on_stop_signal()

    # ---- weights ---------------------------------------------------------------------------
    def weights_pending(self) -> bool:
        with self._weights_lock:
            return self._latest_weights is not None

    def apply_latest_weights(self) -> None:
        with self._weights_lock:
            msg, self._latest_weights = self._latest_weights, None
        if msg is None or (msg.version <= self.version and not self._any_version):
            return
        copy_weights(self.policy, msg)  # checked on arrival (on_weights)
        self.version = msg.version
        self._any_version = False

    def holds_required_weights(self) -> bool:
        """May the credit be spent now? Only with weights of at least `Credits.min_version` from this learner."""
        need = self.credits.min_version
        return need < 0 or (self.version >= need and not self._any_version)

    def await_weights(self, session, since: float) -> None:
        """Wait briefly for the credit's weights; after a second, ask the learner's queryable (a lost put)."""
        self._weights_arrived.clear()
        if not self.weights_pending() and not self._weights_arrived.wait(0.2) and time.monotonic() - since > 1.0:
            latest = bus.fetch_latest(session, wire.weights_key(self.run_id), timeout=1.0)
            if latest is not None:
                self.on_weights(wire.weights_key(self.run_id), latest)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, float]:
        if self.version < 0:
            return self.random_policy(obs)
        a, logp = self.policy.act(obs)
        return a, float(logp)

    # ---- main loop -------------------------------------------------------------------------
    def run(self) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM):  # docker stop / Ctrl-C: finish the step, leave cleanly
            signal.signal(sig, lambda *_: self.on_stop_signal())
        with bus.session_for(self.cfg.bus) as session:
            return self._run(session)

    def on_stop_signal(self) -> None:
        self.stop.set()
        with self.credits.changed:
            self.credits.changed.notify_all()

    def _run(self, session) -> int:
        run, me = self.run_id, self.id
        subs = [bus.subscribe(session, wire.credits_key(run, me), self.on_credits),
                bus.subscribe(session, wire.weights_key(run), self.on_weights),
                bus.subscribe(session, wire.control_key(run), self.on_control),
                bus.watch_alive(session, wire.alive_key(run, "learner", "learner"), self.on_learner_alive)]
        token = bus.declare_alive(session, wire.alive_key(run, "actor", me))
        transitions = bus.data_publisher(session, wire.transitions_key(run, me))
        episodes = bus.data_publisher(session, wire.episodes_key(run, me))
        metrics = session.declare_publisher(wire.metrics_key(run, f"actor-{me}"))
        latest = bus.fetch_latest(session, wire.weights_key(run), timeout=2.0)
        if latest is not None:
            self.on_weights(wire.weights_key(run), latest)
        if not self.wait_first_credit():
            if self.stop.is_set():  # stopped (Ctrl-C, or spf up after another service failed) before any credit
                log.info("actor %s: stopped before the first credit", me)
                return 0
            log.error("actor %s: no learner granted credit within %.0f s on run %s", me,
                      self.cfg.actor.first_credit_timeout_s, run)
            return 2
        self.sent_steps = self.credits.received_steps
        stamp_tx = wire.Stamper(run, me, start_seq=self.credits.received_seq + 1)
        stamp_ep, stamp_m = wire.Stamper(run, me), wire.Stamper(run, me)
        runner = EnvRunner(self.run_cfg.train.env_id, self.seed)
        rows: list[Step] = []
        last_metrics, steps_at_metrics, t_metrics = time.monotonic(), 0, time.monotonic()
        try:
            def flush() -> None:
                transitions.put(wire.encode(self.batch_message(stamp_tx(), rows, runner.steps - len(rows))))
                self.sent_steps += len(rows)
                self.messages_sent += 1
                rows.clear()

            epoch = self.credits.epoch
            waiting_since = time.monotonic()
            while not self.stop.is_set():
                if self.credits.epoch != epoch and self.credits.granted >= 0:
                    # The learner came back (restarted, or after a partition): its count of our steps is the
                    # truth; what it never got is counted as lost (a seq gap), never sent twice.
                    epoch = self.credits.epoch
                    lost = self.sent_steps - self.credits.received_steps
                    self.sent_steps = self.credits.received_steps
                    log.info("actor %s: learner (re)joined holding %d of our steps up to seq %d; %d sent steps lost",
                             me, self.sent_steps, self.credits.received_seq, lost)
                if self.weights_pending() and rows:
                    flush()  # a batch is collected by one policy version (PPO's staleness check needs it)
                self.apply_latest_weights()
                granted = self.credits.granted
                stepped = self.sent_steps + len(rows)
                ready = self.holds_required_weights()
                if ready:
                    waiting_since = time.monotonic()
                if stepped < granted and ready:
                    s = runner.step(self.act)
                    rows.append(s)
                    if s.episode_return is not None:
                        episodes.put(wire.encode(wire.Episode(stamp_ep(), ret=s.episode_return, length=s.episode_length,
                                                              policy_version=self.version, env_steps=runner.steps)))
                if rows and granted >= 0 and (len(rows) >= self.cfg.actor.batch or self.sent_steps + len(rows) >= granted):
                    flush()
                elif stepped >= granted:
                    self.credits.wait_for_more(self.sent_steps, timeout=0.2)
                elif not ready:
                    self.await_weights(session, waiting_since)
                now = time.monotonic()
                if now - last_metrics >= 1.0:
                    rate = (runner.steps - steps_at_metrics) / (now - t_metrics)
                    metrics.put(wire.encode(wire.Metrics(stamp_m(), values={
                        "env_steps": runner.steps, "sent_steps": self.sent_steps, "steps_per_s": rate,
                        "policy_version": self.version, "rejected": self.rejects.total})))
                    last_metrics, steps_at_metrics, t_metrics = now, runner.steps, now
        finally:
            runner.close()
            token.undeclare()
            for sub in subs:
                sub.undeclare()
        log.info("actor %s: stopped after %d env steps, %d sent", me, runner.steps, self.sent_steps)
        return 0

    def wait_first_credit(self) -> bool:
        deadline = time.monotonic() + self.cfg.actor.first_credit_timeout_s
        while self.credits.granted < 0 and not self.stop.is_set():
            if time.monotonic() > deadline:
                return False
            self.credits.wait_for_more(-1, timeout=0.5)
        return not self.stop.is_set()

    def batch_message(self, header: wire.Header, rows: list[Step], first_step: int) -> wire.TransitionBatch:
        with_logp = self.run_cfg.algo == "ppo"
        return wire.TransitionBatch(
            header, policy_version=self.version, first_step=first_step,
            obs=np.stack([r.obs for r in rows]), act=np.stack([r.act for r in rows]),
            rew=np.array([r.rew for r in rows], np.float32), next_obs=np.stack([r.next_obs for r in rows]),
            terminated=np.array([r.terminated for r in rows]), truncated=np.array([r.truncated for r in rows]),
            episode=np.array([r.episode for r in rows], np.int64),
            logp=np.array([r.logp for r in rows], np.float32) if with_logp else None)
