"""The actor as a role: step its envs with the latest weights, send what the learner's credits allow.

An actor steps `actor.envs` environments together, with ONE batched policy forward per step. Each env
is an `EnvLane` with its own stream id (the actor's id with one env, ``<id>-<k>`` with several), seed,
credit state, transition seqs, batches and episodes: to the learner every lane is an actor of its own,
so its exact step count, credits, episode links and reproduction do not depend on K.

The decisions (what may be stepped and sent, when to wait, which weights to take, how to resync
with a new learner) are `credits.CreditState`'s, one per lane; this module holds them under a lock
shared with the callbacks' thread and wires them to the envs and the ports (`ports.py`; the Zenoh
shell is `process.py`). Until the first weights arrive the actor samples uniformly in [-1, 1] (the
warm-up policy, version -1).
"""
from __future__ import annotations

import enum
import logging
import threading

import numpy as np
import torch

from spf_core.agent import make_policy
from spf_core.envs import EnvRunner, Step, env_dims, step_columns, uniform_policy
from spf_core.families import family
from spf_core.numpy_policy import NumpyPolicy
from services.exit_codes import ExitCode
from services.protocol import errors, keys, messages, refusals
from services.protocol.policy_sync import WeightsMismatch, check_weights, copy_weights, policy_shapes
from services.settings import ServiceConfig

from .credits import CreditState
from .ports import ActorPorts

log = logging.getLogger("spf.actor")

FIRST_WEIGHTS_WAIT_S = 0.2   # wait this long for the grant's weights to arrive by themselves ...
FETCH_WEIGHTS_AFTER_S = 1.0  # ... and after this long without them, ask the learner's queryable (a lost put)


def lane_ids(actor_id: str, envs: int) -> list[str]:
    """The stream ids of an actor's envs: its own id for one env, ``<id>-0 .. <id>-<K-1>`` for several."""
    return [actor_id] if envs == 1 else [f"{actor_id}-{k}" for k in range(envs)]


class EnvLane:
    """One env of an actor and everything per env: id, seed, credits, seqs, the rows being collected."""

    def __init__(self, run_id: str, lane_id: str, seed: int, act_dim: int, with_logp: bool):
        self.run_id, self.id, self.seed, self.with_logp = run_id, lane_id, seed, with_logp
        self.credits = CreditState()
        self.random_policy = uniform_policy(np.random.default_rng(seed), act_dim)
        self.runner: EnvRunner | None = None
        self.stamp: messages.Stamper | None = None  # the lane's transition seqs, from its first grant on
        self.rows: list[Step] = []  # stepped, not sent yet
        self.stamp_ep = messages.Stamper(run_id, lane_id)

    @property
    def started(self) -> bool:
        return self.stamp is not None

    @property
    def buffered(self) -> int:
        return len(self.rows)

    @property
    def undelivered(self) -> int:
        """Steps the learner does not count: sent but uncounted, and stepped but never sent."""
        return max(self.credits.sent_steps - self.credits.delivered_steps, 0) + self.buffered

    def open(self, env_id: str) -> None:
        self.runner = EnvRunner(env_id, self.seed)

    def start_if_granted(self) -> None:
        """At this lane's first grant: continue the learner's counts of its steps and seqs."""
        if self.started or not self.credits.has_grant:
            return
        self.stamp = messages.Stamper(self.run_id, self.id, start_seq=self.credits.start())

    def resync_if_due(self) -> None:
        """A new learner took over, or the learner voided this lane's grant: its counts of the lane's steps and
        seqs are the truth from now on (continue at its seq: what it never got is lost, not a gap). The rows
        stepped under the old grant are dropped: they may not fit the new one."""
        if not self.started:
            return
        lost = self.credits.resync()
        if lost is None:
            return
        self.stamp = messages.Stamper(self.run_id, self.id, start_seq=self.credits.last_seq + 1)
        log.info("actor %s: the learner holds %d of our steps up to seq %d; %d sent and %d unsent steps lost",
                 self.id, self.credits.sent_steps, self.credits.last_seq, lost, len(self.rows))
        self.rows = []

    def record(self, s: Step, version: int) -> messages.Episode | None:
        """Keep a step for the next batch; the episode it ended, if it ended one."""
        self.rows.append(s)
        if s.episode_return is None:
            return None
        return messages.Episode(self.stamp_ep(), ret=s.episode_return, length=s.episode_length, policy_version=version,
                            env_steps=self.runner.steps)

    def take_batch(self, version: int) -> messages.TransitionBatch:
        """The rows stepped since the last batch, as the next seq's batch (the rows are then gone)."""
        rows, self.rows = self.rows, []
        cols = step_columns(rows, with_logp=self.with_logp)
        return messages.TransitionBatch(self.stamp(), policy_version=version, first_step=self.runner.steps - len(rows),
                                    **cols)


class Wait(enum.Enum):
    """What a step that stepped no env waits for."""

    NOTHING = "nothing"  # some lane stepped
    CREDIT = "credit"
    WEIGHTS = "weights"  # a grant that must be spent with weights the actor does not hold yet


class Actor:
    def __init__(self, cfg: ServiceConfig):
        torch.set_num_threads(1)
        self.cfg = cfg
        self.run_cfg = cfg.agent.resolve()
        self.run_id, self.id = cfg.run_id, keys.validate_id(cfg.actor_id(), "actor id")
        self.obs_dim, self.act_dim = env_dims(self.run_cfg.train.env_id)
        self.policy = make_policy(self.run_cfg, self.obs_dim, self.act_dim).eval()
        self.forward = NumpyPolicy(self.policy, seed=cfg.actor_seed(self.id))  # its math, without torch's per-op cost
        self.lanes = [EnvLane(self.run_id, i, cfg.actor_seed(i), self.act_dim,
                              family(self.run_cfg.algo).on_policy)
                      for i in lane_ids(self.id, cfg.actor.envs)]
        self.by_id = {lane.id: lane for lane in self.lanes}
        self.rejects = refusals.RejectCounter(log)
        self.changed = threading.Condition()  # guards every lane's credits; notified on grants, loss of learner, stop
        self.stop = threading.Event()
        self.run_stopped = False  # the stop came on the run's control key (not a signal: a leave of this actor)
        self.weights = WeightsSlot(policy_shapes(self.policy), self.obs_dim, self.act_dim)
        self.version = -1  # the weights the policy holds (-1: the uniform warm-up policy)
        self.ports: ActorPorts | None = None
        self.metrics: ActorMetrics | None = None
        self.waiting_since = 0.0  # when the lanes last all held the weights their grants need

    @property
    def sent_steps(self) -> int:
        return sum(lane.credits.sent_steps for lane in self.lanes)

    @property
    def env_steps(self) -> int:
        return sum(lane.runner.steps for lane in self.lanes if lane.runner is not None)

    # callbacks (Zenoh's thread in a process: keep them short)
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
            self.run_stopped = True
            self.on_stop_signal()

    def on_stop_signal(self) -> None:
        self.stop.set()
        with self.changed:
            self.changed.notify_all()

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

    def fetch_weights(self, timeout: float) -> None:
        """The newest published weights, asked for (a late joiner, or a lost put)."""
        latest = self.ports.out.latest_weights(timeout)
        if latest is not None:
            self.on_weights(keys.weights_key(self.run_id), latest)

    def await_weights(self) -> None:
        """Wait briefly for the grant's weights; after a while, ask the learner's queryable (a lost put)."""
        if not self.weights.wait(FIRST_WEIGHTS_WAIT_S) and \
                self.ports.clock() - self.waiting_since > FETCH_WEIGHTS_AFTER_S:
            self.fetch_weights(timeout=1.0)

    def act(self, lanes: list[EnvLane]) -> tuple[np.ndarray, np.ndarray]:
        """Actions and log-probs for these lanes' observations: one batched forward (or the warm-up policy)."""
        if self.version < 0:
            drawn = [lane.random_policy(lane.runner.obs) for lane in lanes]
            return np.stack([a for a, _ in drawn]), np.array([lp for _, lp in drawn], np.float32)
        return self.forward.act(np.stack([lane.runner.obs for lane in lanes]))

    def run(self, ports: ActorPorts) -> int:
        """Wait for a first grant, then step until stopped; waits happen here, never inside a step."""
        self.ports = ports
        self.fetch_weights(timeout=2.0)
        if not self.wait_first_credit():
            if self.stop.is_set():
                return 0
            log.error("actor %s: no learner granted credit within %.0f s on run %s", self.id,
                      self.cfg.actor.first_credit_timeout_s, self.run_id)
            return ExitCode.NO_CREDIT
        self.begin(ports)
        try:
            while not self.stop.is_set():
                wait = self.step()
                if wait is Wait.WEIGHTS:
                    self.await_weights()
                elif wait is Wait.CREDIT:
                    self.wait_for_credit()
        finally:
            finish(self)
        return 0

    def wait_first_credit(self) -> bool:
        deadline = self.ports.clock() + self.cfg.actor.first_credit_timeout_s
        with self.changed:
            return self.changed.wait_for(
                lambda: any(lane.credits.has_grant for lane in self.lanes) or self.stop.is_set(),
                timeout=max(deadline - self.ports.clock(), 0.0)) and not self.stop.is_set()

    def begin(self, ports: ActorPorts) -> None:
        self.ports = ports
        for lane in self.lanes:
            lane.open(self.run_cfg.train.env_id)
        self.metrics = ActorMetrics(messages.Stamper(self.run_id, self.id), ports.clock())
        self.waiting_since = ports.clock()

    def step(self) -> Wait:
        """One pass: start or resync lanes, take new weights, step every lane that may, send full batches."""
        with self.changed:
            for lane in self.lanes:
                lane.start_if_granted()
                lane.resync_if_due()
        if self.weights.pending:
            for lane in self.lanes:  # a batch is collected by one policy version (PPO's staleness check)
                self.flush(lane)
        self.apply_latest_weights()
        with self.changed:
            live = [lane for lane in self.lanes if lane.started]
            stepping = [lane for lane in live if lane.credits.may_step(lane.buffered)]
            unready = [lane for lane in live if not lane.credits.holds_required_weights
                       and not lane.credits.out_of_credit(lane.buffered)]
        if not unready:
            self.waiting_since = self.ports.clock()
        if stepping:
            self.step_lanes(stepping)
        with self.changed:  # one lock round trip for all lanes, not one per lane per step
            full = [lane for lane in live if lane.credits.should_send(lane.buffered, self.cfg.actor.batch)]
        for lane in full:
            self.flush(lane)
        self.send_metrics()
        return Wait.NOTHING if stepping else Wait.WEIGHTS if unready else Wait.CREDIT

    def step_lanes(self, lanes: list[EnvLane]) -> None:
        acts, logps = self.act(lanes)
        for lane, a, logp in zip(lanes, acts, logps):
            episode = lane.record(lane.runner.step_with(a, float(logp)), self.version)
            if episode is not None:
                self.ports.out.episode(episode)

    def flush(self, lane: EnvLane) -> None:
        if not lane.buffered:
            return
        batch = lane.take_batch(self.version)
        with self.changed:  # before the put: a grant answering it may come back first
            lane.credits.sent(batch.n, batch.header.seq)
        self.ports.out.transitions(batch)

    def send_metrics(self, final: bool = False) -> None:
        now = self.ports.clock()
        if final or self.metrics.due(now):  # the counts are summed over the lanes only when a message goes
            self.ports.out.metrics(self.metrics.message(now, self.env_steps, self.sent_steps, self.version,
                                                        self.rejects.total))

    def wait_for_credit(self, timeout: float = 0.2) -> None:
        """Until some lane is granted more than it sent (or a lane not yet started gets its first grant)."""
        with self.changed:
            sent = {lane.id: lane.credits.sent_steps for lane in self.lanes}
            self.changed.wait_for(lambda: self.stop.is_set() or any(
                lane.credits.granted > sent[lane.id] or (not lane.started and lane.credits.has_grant)
                for lane in self.lanes), timeout=timeout)


def finish(actor: Actor) -> None:
    """The actor's way out, whatever ended its loop: `leave`, the final metrics, the envs closed, the closing line."""
    delivered, voided = leave(actor)
    actor.send_metrics(final=True)  # its own count of what it sent, for the recording
    for lane in actor.lanes:
        if lane.runner is not None:
            lane.runner.close()
    log.info("actor %s: stopped after %d env steps, %d sent; %d steps delivered (the learner's count), "
             "%d voided", actor.id, actor.env_steps, actor.sent_steps, delivered, voided)


def leave(actor: Actor) -> tuple[int, int]:
    """A clean leave (stop signal) delivers what it holds: each lane's last partial batch (stepped within its
    grant) goes out, then the actor waits up to ``actor.leave_timeout_s`` for the learner's grants to count
    every batch sent, before its tokens go (a batch arriving after its token went is voided). A lane whose
    learner went has nobody to wait for; nor has a run's own stop (the learner is done, and what it did not
    count is past the budget). Returns (steps the learner counts, steps it does not: `EnvLane.undelivered`)."""
    send_last_batches(actor)
    with actor.changed:
        actor.changed.wait_for(lambda: leave_answered(actor), timeout=actor.cfg.actor.leave_timeout_s)
        return (sum(lane.credits.delivered_steps for lane in actor.lanes),
                sum(lane.undelivered for lane in actor.lanes))


def send_last_batches(actor: Actor) -> None:
    """Each lane's rows stepped within a grant it still holds go out as one last, short batch."""
    for lane in actor.lanes:
        if lane.started and lane.credits.has_grant and not lane.credits.resync_pending:
            actor.flush(lane)


def leave_answered(actor: Actor) -> bool:
    """Nothing left to wait for: the learner's grants count every batch sent, or the run itself stopped."""
    return actor.run_stopped or all(lane.credits.answered or not lane.credits.has_grant for lane in actor.lanes)


class WeightsSlot:
    """The newest weights that passed the shape check and wait for the loop to copy them (Zenoh's thread offers)."""

    def __init__(self, shapes: dict[str, tuple[int, ...]], obs_dim: int, act_dim: int):
        self.shapes, self.obs_dim, self.act_dim = shapes, obs_dim, act_dim
        self._lock = threading.Lock()
        self._latest: messages.Weights | None = None
        self._arrived = threading.Event()

    def offer(self, msg: messages.Weights) -> None:
        """Keep ``msg`` if it fits this policy and is newer than what waits; raise WeightsMismatch if it does not
        fit."""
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


class ActorMetrics:
    """Once a second: env steps, sent steps, steps/s, policy version, rejections (best effort is not enough:
    metrics go RELIABLE like every data stream)."""

    def __init__(self, stamp: messages.Stamper, now: float):
        self.stamp = stamp
        self.t_last, self.steps_at_last = now, 0

    def due(self, now: float) -> bool:
        return now - self.t_last >= 1.0

    def message(self, now: float, env_steps: int, sent_steps: int, version: int, rejected: int) -> messages.Metrics:
        rate = (env_steps - self.steps_at_last) / max(now - self.t_last, 1e-6)
        self.t_last, self.steps_at_last = now, env_steps
        return messages.Metrics(self.stamp(), values={"env_steps": env_steps, "sent_steps": sent_steps,
                                                  "steps_per_s": rate, "policy_version": version,
                                                  "rejected": rejected})
