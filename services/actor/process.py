"""The actor process: step K envs with the latest weights, one batched policy forward per step, and
send what the learner's credits allow.

Each env is its own stream on the wire (`streams.Streams`: `<actor>-<k>`, or `<actor>` for K = 1)
with its own credit state (`credits.CreditState`: what may be stepped and sent, when to wait, which
weights to take, how to resync with a new learner). This module holds them under a lock shared with
Zenoh's callback thread and wires them to the envs and the bus. Until the first weights arrive each
env samples uniformly in [-1, 1] (the warm-up policy, version -1).
"""
from __future__ import annotations

import logging
import threading
import time
import warnings

import numpy as np
import torch

from spf_core.agent import Policy, make_policy
from spf_core.envs import EnvRunner, Step, env_dims, step_columns, uniform_policy
from services.exit_codes import ExitCode

from services.protocol import bus, wire
from services.protocol.policy_sync import WeightsMismatch, check_weights, copy_weights, policy_shapes
from services.settings import ServiceConfig
from services.signals import stop_on_signals

from .streams import Streams, stream_ids

log = logging.getLogger("spf.actor")

FIRST_WEIGHTS_WAIT_S = 0.2   # wait this long for the grant's weights to arrive by themselves ...
FETCH_WEIGHTS_AFTER_S = 1.0  # ... and after this long without them, ask the learner's queryable (a lost put)


class TracedPolicy:
    """`Policy.act` for [n, D] observations through TorchScript traces of its eval-mode forward, one per batch
    size n (at most K): the same ops on the same tensors (copied weights apply at once), with less of eager
    mode's per-op overhead, which is most of a small policy's forward on the actors' hot path."""

    def __init__(self, policy: Policy):
        self.policy = policy.eval()
        self.traces: dict[int, torch.jit.ScriptModule] = {}

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode():
            x = torch.from_numpy(obs)
            trace = self.traces.get(len(obs))
            if trace is None:
                with warnings.catch_warnings():  # shape-dependent Python in the forward: traced per batch size
                    warnings.simplefilter("ignore", torch.jit.TracerWarning)
                    warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit.trace, still the fastest here
                    trace = self.traces[len(obs)] = torch.jit.trace(self.policy, (x,), check_trace=False)
            a, logp = trace(x)
        return a.numpy(), logp.numpy()


class Actor:
    def __init__(self, cfg: ServiceConfig):
        torch.set_num_threads(1)
        self.cfg = cfg
        self.run_cfg = cfg.agent.resolve()
        self.run_id, self.id = cfg.run_id, wire.validate_id(cfg.actor_id(), "actor id")
        self.seed = cfg.actor_seed(self.id)
        self.stream_ids = stream_ids(self.id, cfg.actor.envs)
        self.seeds = [cfg.actor_seed(s) for s in self.stream_ids]  # K = 1: the actor's own seed, as ever
        self.obs_dim, self.act_dim = env_dims(self.run_cfg.train.env_id)
        self.policy = make_policy(self.run_cfg, self.obs_dim, self.act_dim).eval()
        self.batched_act = TracedPolicy(self.policy)
        self.random_policies = [uniform_policy(np.random.default_rng(seed), self.act_dim) for seed in self.seeds]
        torch.manual_seed(self.seed)
        self.rejects = wire.RejectCounter(log)
        self.streams = Streams(self.stream_ids)
        self.changed = threading.Condition()  # guards `streams`; notified on every grant, loss of learner, stop
        self.stop = threading.Event()
        self.weights = WeightsSlot(policy_shapes(self.policy), self.obs_dim, self.act_dim)
        self.messages_sent = 0

    @property
    def version(self) -> int:
        return self.streams.version

    @property
    def sent_steps(self) -> int:
        return self.streams.sent_steps

    # bus callbacks (Zenoh's thread: keep them short)
    def on_credits(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, wire.Credits, self.run_id)
        if msg is None or msg.actor != wire.parse_key(key)[2]:
            return
        with self.changed:
            new_learner = self.streams.on_credits(msg)
            self.changed.notify_all()
        if new_learner:
            log.warning("actor %s: a new learner took over (its credit seq restarted); resyncing", msg.actor)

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
                self.streams.learner_gone()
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
            if not self.streams.accepts_weights(msg.version):
                return
        copy_weights(self.policy, msg)  # checked on arrival (on_weights)
        with self.changed:
            self.streams.adopt_weights(msg.version)

    def await_weights(self, session, since: float) -> None:
        """Wait briefly for the grant's weights; after a while, ask the learner's queryable (a lost put)."""
        if not self.weights.wait(FIRST_WEIGHTS_WAIT_S) and time.monotonic() - since > FETCH_WEIGHTS_AFTER_S:
            latest = bus.fetch_latest(session, wire.weights_key(self.run_id), timeout=1.0)
            if latest is not None:
                self.on_weights(wire.weights_key(self.run_id), latest)

    def act(self, obs: np.ndarray, envs: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Actions and log-probs [n, A], [n] for the observations [n, D] of ``envs``: ONE policy forward."""
        if self.version < 0:
            pairs = [self.random_policies[k](o) for k, o in zip(envs, obs)]
            return np.stack([a for a, _ in pairs]), np.array([lp for _, lp in pairs], np.float32)
        return self.batched_act(obs)

    # main loop
    def run(self) -> int:
        stop_on_signals(self.on_stop_signal)  # docker stop / Ctrl-C: finish the step, leave cleanly
        with bus.session_for(self.cfg.bus) as session:
            return self._run(session)

    def _run(self, session) -> int:
        run, me = self.run_id, self.id
        subs = [bus.subscribe(session, wire.credits_key(run, s), self.on_credits) for s in self.stream_ids]
        subs += [bus.subscribe(session, wire.weights_key(run), self.on_weights),
                 bus.subscribe(session, wire.control_key(run), self.on_control),
                 bus.watch_alive(session, wire.alive_key(run, "learner", "learner"), self.on_learner_alive)]
        tokens = [bus.declare_alive(session, wire.alive_key(run, "actor", s)) for s in self.stream_ids]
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
            return self.changed.wait_for(lambda: self.streams.has_grant or self.stop.is_set(),
                                         timeout=max(deadline - time.monotonic(), 0.0)) and not self.stop.is_set()

    def collect(self, session) -> None:
        """Step the envs (one batched forward for all that may step) and send batches until stopped."""
        run = self.run_id
        streams = self.streams.list
        senders: list[BatchSender | None] = [None] * len(streams)
        transitions = [bus.data_publisher(session, wire.transitions_key(run, s)) for s in self.stream_ids]
        episodes = [bus.data_publisher(session, wire.episodes_key(run, s)) for s in self.stream_ids]
        stamp_ep = [wire.Stamper(run, s) for s in self.stream_ids]
        metrics = ActorMetrics(self, bus.data_publisher(session, wire.metrics_key(run, f"actor-{self.id}")))
        runners = [EnvRunner(self.run_cfg.train.env_id, seed) for seed in self.seeds]
        batch = self.cfg.actor.batch
        waiting_since = time.monotonic()
        env_steps = 0
        try:
            while not self.stop.is_set():
                with self.changed:
                    started = self.streams.start_granted()
                for k, first_seq in started:  # a stream's seqs start where the learner's count of it ends
                    senders[k] = BatchSender(self, streams[k], transitions[k], first_seq)
                for k in self.resync_if_new_learner():  # continue at the new learner's seq: what it never got
                    senders[k].stamp = wire.Stamper(run, streams[k].id,  # is lost, not a gap
                                                    start_seq=streams[k].credits.grant.received_seq + 1)
                if self.weights.pending:
                    for k in self.streams.with_rows():
                        senders[k].flush(runners[k].steps)  # a batch is collected by one policy version (PPO)
                self.apply_latest_weights()
                with self.changed:
                    plan = self.streams.plan()
                if not plan.lacks_weights:
                    waiting_since = time.monotonic()
                if plan.step:
                    obs = np.stack([runners[k].obs for k in plan.step])
                    acts, logps = self.act(obs, plan.step)
                    for j, k in enumerate(plan.step):
                        s = runners[k].step_action(acts[j], float(logps[j]))
                        streams[k].rows.append(s)
                        if s.episode_return is not None:
                            episodes[k].put(wire.encode(wire.Episode(
                                stamp_ep[k](), ret=s.episode_return, length=s.episode_length,
                                policy_version=self.version, env_steps=runners[k].steps)))
                    env_steps += len(plan.step)
                with self.changed:
                    send = self.streams.to_send(batch)
                for k in send:
                    senders[k].flush(runners[k].steps)
                if not plan.step and not send:
                    if plan.lacks_weights:
                        self.await_weights(session, waiting_since)
                    else:
                        self.wait_for_credit()
                metrics.maybe_send(env_steps)
        finally:
            metrics.maybe_send(env_steps, final=True)  # its own count of what it sent, for the recording
            for r in runners:
                r.close()
            log.info("actor %s: stopped after %d env steps in %d envs, %d sent", self.id, env_steps,
                     len(runners), self.sent_steps)

    def resync_if_new_learner(self) -> list[int]:
        """The streams a new learner took over: its counts of their steps and seqs are the truth from now on."""
        with self.changed:
            resynced = self.streams.resync()
        for k, lost, held, seq in resynced:
            log.info("actor %s: learner (re)joined holding %d of our steps up to seq %d; %d sent steps lost",
                     self.stream_ids[k], held, seq, lost)
        return [k for k, *_ in resynced]

    def wait_for_credit(self, timeout: float = 0.2) -> None:
        with self.changed:
            sent = [s.credits.sent_steps for s in self.streams.list]
            self.changed.wait_for(lambda: self.streams.credit_grew(sent) or self.stop.is_set(), timeout=timeout)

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
    """One env stream's transition batches: its rows since the last send, and their seq stamps."""

    def __init__(self, actor: Actor, stream, publisher, first_seq: int):
        self.actor, self.stream, self.publisher = actor, stream, publisher
        self.stamp = wire.Stamper(actor.run_id, stream.id, start_seq=first_seq)

    def flush(self, runner_steps: int) -> None:
        rows = self.stream.rows
        self.publisher.put(wire.encode(self.actor.batch_message(self.stamp(), rows, runner_steps - len(rows))))
        with self.actor.changed:
            self.stream.credits.sent(len(rows))
            self.stream.rows = []
        self.actor.messages_sent += 1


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
            "policy_version": a.version, "rejected": a.rejects.total, "envs": len(a.stream_ids)})))
        self.t_last, self.steps_at_last = now, env_steps
