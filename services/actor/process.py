"""The actor process: step its envs with the latest weights, send what the learner's credits allow.

An actor steps `actor.envs` environments together, with ONE batched policy forward per step. Each env
is an `EnvLane` with its own stream id (the actor's id with one env, ``<id>-<k>`` with several), seed,
credit state, transition seqs, batches and episodes: to the learner every lane is an actor of its own,
so its exact step count, credits, episode links and reproduction do not depend on K.

The decisions (what may be stepped and sent, when to wait, which weights to take, how to resync
with a new learner) are `credits.CreditState`'s, one per lane; this module holds them under a lock
shared with Zenoh's callback thread and wires them to the envs and the bus. Until the first weights
arrive the actor samples uniformly in [-1, 1] (the warm-up policy, version -1).
"""
from __future__ import annotations

import logging
import threading
import time

import numpy as np
import torch

from spf_core.agent import make_policy
from spf_core.envs import EnvRunner, Step, env_dims, step_columns, uniform_policy
from spf_core.numpy_policy import NumpyPolicy
from services.exit_codes import ExitCode

from services.protocol import bus, codec, errors, keys, messages, refusals
from services.protocol.policy_sync import WeightsMismatch, check_weights, copy_weights, policy_shapes
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .credits import CreditState

log = logging.getLogger("spf.actor")

FIRST_WEIGHTS_WAIT_S = 0.2   # wait this long for the grant's weights to arrive by themselves ...
FETCH_WEIGHTS_AFTER_S = 1.0  # ... and after this long without them, ask the learner's queryable (a lost put)


def lane_ids(actor_id: str, envs: int) -> list[str]:
    """The stream ids of an actor's envs: its own id for one env, ``<id>-0 .. <id>-<K-1>`` for several."""
    return [actor_id] if envs == 1 else [f"{actor_id}-{k}" for k in range(envs)]


class EnvLane:
    """One env of an actor and everything per env: id, seed, credits, seqs, the batch being collected."""

    def __init__(self, actor: "Actor", lane_id: str, seed: int):
        self.actor, self.id, self.seed = actor, lane_id, seed
        self.credits = CreditState()
        self.random_policy = uniform_policy(np.random.default_rng(seed), actor.act_dim)
        self.runner: EnvRunner | None = None
        self.sender: BatchSender | None = None
        self.publisher = self.episodes = None  # the lane's transitions and episodes publishers (open())
        self.stamp_ep = messages.Stamper(actor.run_id, lane_id)

    @property
    def started(self) -> bool:
        return self.sender is not None

    @property
    def buffered(self) -> int:
        return len(self.sender.rows) if self.sender is not None else 0

    def open(self, session) -> None:
        run = self.actor.run_id
        self.publisher = bus.data_publisher(session, keys.transitions_key(run, self.id))
        self.episodes = bus.data_publisher(session, keys.episodes_key(run, self.id))
        self.runner = EnvRunner(self.actor.run_cfg.train.env_id, self.seed)

    def start_if_granted(self) -> None:
        """At this lane's first grant: continue the learner's counts of its steps and seqs."""
        if self.started or not self.credits.has_grant:
            return
        self.sender = BatchSender(self, self.publisher, self.credits.start())

    def resync_if_new_learner(self) -> None:
        """A new learner took over: its counts of this lane's steps and seqs are the truth from now on
        (continue at its seq: what it never got is lost, not a gap)."""
        if not self.started:
            return
        lost = self.credits.resync()
        if lost is None:
            return
        seq = self.credits.grant.received_seq
        self.sender.stamp = messages.Stamper(self.actor.run_id, self.id, start_seq=seq + 1)
        log.info("actor %s: learner (re)joined holding %d of our steps up to seq %d; %d sent steps lost",
                 self.id, self.credits.sent_steps, seq, lost)

    def record(self, s: Step) -> None:
        self.sender.rows.append(s)
        if s.episode_return is not None:
            self.episodes.put(codec.encode(messages.Episode(self.stamp_ep(), ret=s.episode_return, length=s.episode_length,
                                                       policy_version=self.actor.version,
                                                       env_steps=self.runner.steps)))

    def flush(self) -> None:
        if self.buffered:
            self.sender.flush(self.runner.steps)


class Actor:
    def __init__(self, cfg: ServiceConfig):
        torch.set_num_threads(1)
        self.cfg = cfg
        self.run_cfg = cfg.agent.resolve()
        self.run_id, self.id = cfg.run_id, keys.validate_id(cfg.actor_id(), "actor id")
        self.obs_dim, self.act_dim = env_dims(self.run_cfg.train.env_id)
        self.policy = make_policy(self.run_cfg, self.obs_dim, self.act_dim).eval()
        self.forward = NumpyPolicy(self.policy, seed=cfg.actor_seed(self.id))  # its math, without torch's per-op cost
        self.lanes = [EnvLane(self, i, cfg.actor_seed(i)) for i in lane_ids(self.id, cfg.actor.envs)]
        self.by_id = {lane.id: lane for lane in self.lanes}
        self.rejects = refusals.RejectCounter(log)
        self.changed = threading.Condition()  # guards every lane's credits; notified on grants, loss of learner, stop
        self.stop = threading.Event()
        self.weights = WeightsSlot(policy_shapes(self.policy), self.obs_dim, self.act_dim)
        self.version = -1  # the weights the policy holds (-1: the uniform warm-up policy)

    @property
    def sent_steps(self) -> int:
        return sum(lane.credits.sent_steps for lane in self.lanes)

    @property
    def env_steps(self) -> int:
        return sum(lane.runner.steps for lane in self.lanes if lane.runner is not None)

    # bus callbacks (Zenoh's thread: keep them short)
    def on_credits(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, messages.Credits, self.run_id)
        lane = self.by_id.get(msg.actor) if msg is not None else None
        if lane is None:
            return
        with self.changed:
            new_learner = lane.credits.on_credits(msg)
            self.changed.notify_all()
        if new_learner:
            log.warning("actor %s: a new learner took over (its credit seq restarted); resyncing", lane.id)

    def on_weights(self, key: str, payload: bytes) -> None:
        """Every weights message is checked as it arrives (so each bad one is counted); the newest good one waits."""
        msg = self.rejects.decode(key, payload, messages.Weights, self.run_id)
        if msg is None:
            return
        try:
            self.weights.offer(msg)
        except WeightsMismatch as exc:
            self.rejects.count(errors.WireError("shape", str(exc)), key)

    def on_learner_alive(self, key: str, alive: bool) -> None:
        if not alive:
            log.warning("actor %s: the learner is gone; pausing until a learner grants credit again", self.id)
            with self.changed:
                for lane in self.lanes:
                    lane.credits.learner_gone()
                self.changed.notify_all()

    def on_control(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, messages.Control, self.run_id)
        if msg is not None and msg.command == "stop":
            log.info("actor %s: stop requested (%s)", self.id, msg.reason)
            self.on_stop_signal()

    def on_stop_signal(self) -> None:
        self.stop.set()
        with self.changed:
            self.changed.notify_all()

    # weights
    def apply_latest_weights(self) -> None:
        """Copy the newest waiting weights if some lane takes them; every lane then holds that version (one policy)."""
        msg = self.weights.take()
        if msg is None:
            return
        with self.changed:
            if not any(lane.credits.accepts_weights(msg.version) for lane in self.lanes):
                return
        copy_weights(self.policy, msg)  # checked on arrival (on_weights)
        self.forward.refresh()
        with self.changed:
            for lane in self.lanes:
                lane.credits.adopt_weights(msg.version)
            self.version = msg.version

    def await_weights(self, session, since: float) -> None:
        """Wait briefly for the grant's weights; after a while, ask the learner's queryable (a lost put)."""
        if not self.weights.wait(FIRST_WEIGHTS_WAIT_S) and time.monotonic() - since > FETCH_WEIGHTS_AFTER_S:
            latest = bus.fetch_latest(session, keys.weights_key(self.run_id), timeout=1.0)
            if latest is not None:
                self.on_weights(keys.weights_key(self.run_id), latest)

    def act(self, lanes: list[EnvLane]) -> tuple[np.ndarray, np.ndarray]:
        """Actions and log-probs for these lanes' observations: one batched forward (or the warm-up policy)."""
        if self.version < 0:
            drawn = [lane.random_policy(lane.runner.obs) for lane in lanes]
            return np.stack([a for a, _ in drawn]), np.array([lp for _, lp in drawn], np.float32)
        return self.forward.act(np.stack([lane.runner.obs for lane in lanes]))

    # main loop
    def run(self) -> int:
        stop_on_signals(self.on_stop_signal)  # docker stop / Ctrl-C: finish the step, leave cleanly
        with bus.session_for(self.cfg.bus) as session:
            return self._run(session)

    def _run(self, session) -> int:
        run = self.run_id
        subs = [bus.subscribe(session, keys.credits_key(run, lane.id), self.on_credits) for lane in self.lanes]
        subs += [bus.subscribe(session, keys.weights_key(run), self.on_weights),
                 bus.subscribe(session, keys.control_key(run), self.on_control),
                 bus.watch_alive(session, keys.alive_key(run, *keys.LEARNER), self.on_learner_alive)]
        tokens = [bus.declare_alive(session, keys.alive_key(run, keys.ACTOR_ROLE, lane.id)) for lane in self.lanes]
        try:
            latest = bus.fetch_latest(session, keys.weights_key(run), timeout=2.0)
            if latest is not None:
                self.on_weights(keys.weights_key(run), latest)
            if not self.wait_first_credit():
                if self.stop.is_set():
                    return 0
                log.error("actor %s: no learner granted credit within %.0f s on run %s", self.id,
                          self.cfg.actor.first_credit_timeout_s, run)
                return ExitCode.NO_CREDIT
            self.collect(session)
        finally:
            for token in tokens:
                token.undeclare()
            for sub in subs:
                sub.undeclare()
        return 0

    def wait_first_credit(self) -> bool:
        deadline = time.monotonic() + self.cfg.actor.first_credit_timeout_s
        with self.changed:
            return self.changed.wait_for(lambda: any(lane.credits.has_grant for lane in self.lanes) or self.stop.is_set(),
                                         timeout=max(deadline - time.monotonic(), 0.0)) and not self.stop.is_set()

    def collect(self, session) -> None:
        """Step the envs and send batches until stopped, as each lane's credit state allows."""
        for lane in self.lanes:
            lane.open(session)
        metrics = ActorMetrics(self, bus.data_publisher(session, keys.metrics_key(self.run_id, keys.actor_service(self.id))))
        waiting_since = time.monotonic()
        try:
            while not self.stop.is_set():
                with self.changed:
                    for lane in self.lanes:
                        lane.start_if_granted()
                        lane.resync_if_new_learner()
                if self.weights.pending:
                    for lane in self.lanes:  # a batch is collected by one policy version (PPO's staleness check)
                        lane.flush()
                self.apply_latest_weights()
                with self.changed:
                    live = [lane for lane in self.lanes if lane.started]
                    stepping = [lane for lane in live if lane.credits.may_step(lane.buffered)]
                    unready = [lane for lane in live if not lane.credits.holds_required_weights
                               and not lane.credits.out_of_credit(lane.buffered)]
                if not unready:
                    waiting_since = time.monotonic()
                if stepping:
                    self.step_lanes(stepping)
                with self.changed:  # one lock round trip for all lanes, not one per lane per step
                    full = [lane for lane in live if lane.credits.should_send(lane.buffered, self.cfg.actor.batch)]
                for lane in full:
                    lane.flush()
                if not stepping:
                    if unready:
                        self.await_weights(session, waiting_since)
                    else:
                        self.wait_for_credit()
                metrics.maybe_send(self.env_steps)
        finally:
            metrics.maybe_send(self.env_steps, final=True)  # its own count of what it sent, for the recording
            for lane in self.lanes:
                if lane.runner is not None:
                    lane.runner.close()
            log.info("actor %s: stopped after %d env steps, %d sent", self.id, self.env_steps, self.sent_steps)

    def step_lanes(self, lanes: list[EnvLane]) -> None:
        acts, logps = self.act(lanes)
        for lane, a, logp in zip(lanes, acts, logps):
            lane.record(lane.runner.step_with(a, float(logp)))

    def wait_for_credit(self, timeout: float = 0.2) -> None:
        """Until some lane is granted more than it sent (or a lane not yet started gets its first grant)."""
        with self.changed:
            sent = {lane.id: lane.credits.sent_steps for lane in self.lanes}
            self.changed.wait_for(lambda: self.stop.is_set() or any(
                lane.credits.granted > sent[lane.id] or (not lane.started and lane.credits.has_grant)
                for lane in self.lanes), timeout=timeout)


class WeightsSlot:
    """The newest weights that passed the shape check and wait for the loop to copy them (Zenoh's thread offers)."""

    def __init__(self, shapes: dict[str, tuple[int, ...]], obs_dim: int, act_dim: int):
        self.shapes, self.obs_dim, self.act_dim = shapes, obs_dim, act_dim
        self._lock = threading.Lock()
        self._latest: messages.Weights | None = None
        self._arrived = threading.Event()

    def offer(self, msg: messages.Weights) -> None:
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

    def take(self) -> messages.Weights | None:
        with self._lock:
            msg, self._latest = self._latest, None
            self._arrived.clear()
        return msg

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for weights to be waiting; True if some are."""
        return self._arrived.wait(timeout)


class BatchSender:
    """A lane's transition batches: the rows collected since the last send, and their seq stamps."""

    def __init__(self, lane: EnvLane, publisher, first_seq: int):
        self.lane, self.publisher = lane, publisher
        self.stamp = messages.Stamper(lane.actor.run_id, lane.id, start_seq=first_seq)
        self.rows: list[Step] = []

    def flush(self, runner_steps: int) -> None:
        rows, actor = self.rows, self.lane.actor
        self.publisher.put(codec.encode(self.batch_message(self.stamp(), rows, runner_steps - len(rows))))
        with actor.changed:
            self.lane.credits.sent(len(rows))
        self.rows = []

    def batch_message(self, header: messages.Header, rows: list[Step], first_step: int) -> messages.TransitionBatch:
        actor = self.lane.actor
        cols = step_columns(rows, with_logp=actor.run_cfg.algo == "ppo")
        return messages.TransitionBatch(header, policy_version=actor.version, first_step=first_step, **cols)


class ActorMetrics:
    """Once a second: env steps, sent steps, steps/s, policy version, rejections (best effort is not enough:
    metrics go RELIABLE like every data stream)."""

    def __init__(self, actor: Actor, publisher):
        self.actor, self.publisher = actor, publisher
        self.stamp = messages.Stamper(actor.run_id, actor.id)
        self.t_last, self.steps_at_last = time.monotonic(), 0

    def maybe_send(self, env_steps: int, final: bool = False) -> None:
        now = time.monotonic()
        if now - self.t_last < 1.0 and not final:
            return
        a = self.actor
        rate = (env_steps - self.steps_at_last) / max(now - self.t_last, 1e-6)
        self.publisher.put(codec.encode(messages.Metrics(self.stamp(), values={
            "env_steps": env_steps, "sent_steps": a.sent_steps, "steps_per_s": rate,
            "policy_version": a.version, "rejected": a.rejects.total})))
        self.t_last, self.steps_at_last = now, env_steps
