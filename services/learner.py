"""The learner process: ingest actors' transitions, train, publish weights, grant credits.

One thread runs the loop below; Zenoh's threads only enqueue (bus.Inbox) or set flags.

    drain inbox -> strict decode, seq check, credit check -> replay (and PPO rollout)
    SAC: updates until rl_updates == (global env steps - warm-up) * utd   (the paper's 1:1)
    PPO: K2 aux updates per K2 ingested steps; PPO epochs once the rollout is complete
    grant credits so actors run at most `credit_window` steps ahead of the updates
    weights every N updates, metrics every second, evaluation every E env steps, checkpoints

Global env steps are counted from what was *received*, so they are exact: credits never let the
actors together exceed `train.total_steps`, and a batch beyond an actor's credit is refused.
"""
from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from spf_core.agent import make_policy
from spf_core.checkpoint import load_checkpoint, restore, save_checkpoint, state_hash
from spf_core.envs import env_dims, evaluate

from . import bus, wire
from .policy_sync import weights_message
from .settings import ServiceConfig
from .training import TrainingCore

log = logging.getLogger("spf.learner")


@dataclass
class ActorBook:
    """What the learner knows of one actor id."""

    stream: int
    received: int = 0
    granted: int = 0
    next_seq: int = 0
    gaps: int = 0
    duplicates: int = 0
    alive: bool = False


@dataclass
class Counters:
    over_credit: int = 0
    stale: int = 0
    wrong_sender: int = 0
    evals: int = 0
    extra: dict = field(default_factory=dict)


@dataclass
class LoopMarks:
    """When the loop last did each periodic thing (RL updates or monotonic seconds)."""

    updates_at_weights: int
    updates_at_ckpt: int
    updates_at_metrics: int
    t_metrics: float
    t_credits: float = 0.0


class Outbox:
    """The learner's side of the bus: every key it publishes on, one header Stamper per key."""

    def __init__(self, session, run: str):
        self.session, self.run = session, run
        self._weights = bus.LatestValue(session, wire.weights_key(run))
        self._metrics = session.declare_publisher(wire.metrics_key(run, "learner"))
        self._eval = bus.data_publisher(session, wire.eval_key(run))
        self._control = bus.data_publisher(session, wire.control_key(run))
        self._trace = bus.data_publisher(session, wire.trace_key(run))
        self._credits: dict[str, object] = {}
        # The evaluator thread stamps "eval" while the loop stamps the rest: create the shared dict's
        # entries up front; per-actor credit stamps are added by the loop thread only.
        self._stamps = {k: wire.Stamper(run, "learner") for k in ("weights", "metrics", "eval", "control", "trace")}

    def stamp(self, stream: str) -> wire.Header:
        if stream not in self._stamps:
            self._stamps[stream] = wire.Stamper(self.run, "learner")
        return self._stamps[stream]()

    def weights(self, msg: wire.Weights) -> None:
        self._weights.put(wire.encode(msg))

    def metrics(self, values: dict[str, float]) -> None:
        self._metrics.put(wire.encode(wire.Metrics(self.stamp("metrics"), values=values)))

    def eval(self, at: int, version: int, returns: list[float], lengths: list[int]) -> None:
        self._eval.put(wire.encode(wire.Eval(self.stamp("eval"), env_steps=at, policy_version=version,
                                             returns=[float(r) for r in returns], lengths=[int(x) for x in lengths])))

    def trace(self, ops: list) -> None:
        if ops:
            self._trace.put(wire.encode(wire.Trace(self.stamp("trace"), ops=ops)))

    def credits(self, actors: dict[str, ActorBook], min_version: int) -> None:
        for actor, b in actors.items():
            if actor not in self._credits:
                self._credits[actor] = bus.data_publisher(self.session, wire.credits_key(self.run, actor))
            self._credits[actor].put(wire.encode(wire.Credits(
                self.stamp(f"credits/{actor}"), actor=actor, granted=b.granted, received_seq=b.next_seq - 1,
                received_steps=b.received, min_version=min_version)))

    def stop(self, reason: str) -> None:
        self._control.put(wire.encode(wire.Control(self.stamp("control"), command="stop", reason=reason)))

    def close(self) -> None:
        self._weights.close()


class Learner:
    def __init__(self, cfg: ServiceConfig):
        self.cfg = cfg
        self.rc = cfg.agent.resolve()
        torch.set_num_threads(self.rc.train.torch_threads)
        self.run_id = cfg.run_id
        self.obs_dim, self.act_dim = env_dims(self.rc.train.env_id)
        self.core = TrainingCore(self.rc, self.obs_dim, self.act_dim)
        self.agent, self.buffer, self.metrics = self.core.agent, self.core.buffer, self.core.metrics
        self.actors: dict[str, ActorBook] = {}
        self.counters = Counters()
        self.rejects = wire.RejectCounter(log)
        self.env_steps = 0
        self.version = 0
        self.version_updates: dict[int, int] = {}  # weights version -> RL updates when it was published
        self.rollout_version = -1  # PPO: the weights this epoch's credits must be spent with (Credits.min_version)
        self.pretrained = False
        self.epoch_start = 0
        self.rollout: list[wire.TransitionBatch] = []
        self.aux_debt = 0
        self.next_eval = self.rc.train.eval_interval
        self.stop = threading.Event()
        self.last_update_rate = 0.0
        self.out: Outbox | None = None  # the bus side, while run() holds a session
        self.marks: LoopMarks | None = None
        self._alive_lock = threading.Lock()
        self._alive_events: list[tuple[str, bool]] = []
        self._eval_thread: threading.Thread | None = None
        self._eval_queue: list[int] = []
        self._last_scheduled = -1
        ckpt_dir = Path(cfg.learner.checkpoint_dir)
        self.ckpt_path = (ckpt_dir / self.run_id if cfg.learner.checkpoint_per_run else ckpt_dir) / "latest.pt"
        if cfg.learner.resume:
            self.resume()

    # ---- checkpoints ------------------------------------------------------------------------
    def resume(self) -> None:
        if not self.ckpt_path.exists():
            log.warning("learner: --resume but no checkpoint at %s; starting fresh", self.ckpt_path)
            return
        extra = restore(self.agent, load_checkpoint(self.ckpt_path), self.buffer)
        self.env_steps, self.version = int(extra["env_steps"]), int(extra["version"])
        self.pretrained, self.epoch_start = bool(extra["pretrained"]), int(extra["epoch_start"])
        self.next_eval = int(extra["next_eval"])
        for actor, (stream, received, next_seq) in extra["actors"].items():
            # Credits granted but not received before the crash are void: granted = received.
            self.core.streams[actor] = int(stream)
            self.actors[actor] = ActorBook(int(stream), int(received), int(received), int(next_seq))
        log.info("learner: resumed %s at %d env steps, %d updates, weights v%d", self.ckpt_path, self.env_steps,
                 int(self.agent.rl_updates), self.version)

    def checkpoint(self) -> None:
        extra = {"env_steps": self.env_steps, "version": self.version, "pretrained": self.pretrained,
                 "epoch_start": self.epoch_start, "next_eval": self.next_eval,
                 "actors": {a: [b.stream, b.received, b.next_seq] for a, b in self.actors.items()}}
        save_checkpoint(self.ckpt_path, self.agent, self.buffer, extra)

    # ---- ingestion --------------------------------------------------------------------------
    def book(self, actor: str) -> ActorBook:
        if actor not in self.actors:
            self.actors[actor] = ActorBook(stream=self.core.stream(actor))
        return self.actors[actor]

    def ingest(self, key: str, payload: bytes) -> None:
        msg = self.rejects.decode(key, payload, wire.TransitionBatch, self.run_id)
        if msg is None:
            return
        _, _, actor = wire.parse_key(key)
        if msg.header.sender != actor:
            self.counters.wrong_sender += 1
            return
        if msg.obs.shape[1] != self.obs_dim or msg.act.shape[1] != self.act_dim:
            self.rejects.count(wire.WireError("shape", f"transitions of obs dim {msg.obs.shape[1]} / act dim "
                                                       f"{msg.act.shape[1]}, env has {self.obs_dim} / {self.act_dim}"), key)
            return
        b = self.book(actor)
        if not self.accept_seq(b, msg.header.seq):
            return
        if b.received + msg.n > b.granted:
            self.counters.over_credit += 1
            return
        b.received += msg.n
        self.env_steps += msg.n
        self.store(msg)

    def accept_seq(self, b: ActorBook, seq: int) -> bool:
        """Duplicates are dropped; a gap (messages lost in between) is counted and the batch kept."""
        if seq < b.next_seq:
            b.duplicates += 1
            return False
        b.gaps += seq - b.next_seq
        b.next_seq = seq + 1
        return True

    def store(self, msg: wire.TransitionBatch) -> None:
        self.core.store(msg)
        if self.rc.algo == "ppo" and self.pretrained:
            if self.policy_lag(msg.policy_version) > self.rc.ppo.max_policy_lag or msg.logp is None:
                self.counters.stale += 1
            else:
                self.rollout.append(msg)
            self.aux_debt += msg.n

    def policy_lag(self, version: int) -> float:
        """PPO updates since weights `version` were published (evaluations republish without an update)."""
        if version not in self.version_updates:
            return float("inf")
        return int(self.agent.rl_updates) - self.version_updates[version]

    # ---- training -----------------------------------------------------------------------------
    @property
    def warmup(self) -> int:
        return min(self.rc.train.warmup_steps, self.rc.train.total_steps)

    def sac_updates_due(self) -> int:
        if self.cfg.learner.free_running:
            return 1 if len(self.buffer) else 0
        return int((self.env_steps - self.warmup) * self.rc.sac.utd) - int(self.agent.rl_updates)

    def train(self) -> bool:
        """Do up to max_updates_per_poll updates; True if any work was done."""
        if not self.pretrained:
            if self.env_steps < self.warmup:
                return False
            self.core.pretrain()
            self.pretrained = True
            self.epoch_start = self.env_steps
            return True
        return self.train_sac() if self.rc.algo == "sac" else self.train_ppo()

    def train_sac(self) -> bool:
        n = min(self.sac_updates_due(), self.cfg.learner.max_updates_per_poll)
        if n > 0:
            self.core.sac(n)
        return n > 0

    def train_ppo(self) -> bool:
        k2 = self.rc.ppo.aux_interval
        did = False
        while self.aux_debt >= k2:
            self.core.aux(k2)
            self.aux_debt -= k2
            did = True
        if self.rollout_complete():
            if self.rollout:
                self.core.ppo(self.rollout)
            self.rollout = []
            self.epoch_start = self.env_steps
            return True
        return did

    def rollout_complete(self) -> bool:
        rows = sum(m.n for m in self.rollout)
        outstanding = sum(b.granted - b.received for b in self.actors.values())
        return rows >= self.rc.ppo.rollout_steps or (self.env_steps >= self.credit_limit() and outstanding == 0
                                                      and self.env_steps > self.epoch_start)

    # ---- credits --------------------------------------------------------------------------------
    def credit_limit(self) -> int:
        """The most global env steps the actors may have taken by now."""
        total = self.rc.train.total_steps
        if not self.pretrained:
            return self.warmup
        if self.rc.algo == "ppo":
            return min(self.epoch_start + self.rc.ppo.rollout_steps, total)
        alive = max(1, sum(b.alive for b in self.actors.values()))
        window = self.cfg.learner.credit_window * alive
        if self.cfg.learner.free_running:
            return min(self.env_steps + window, total)
        return min(self.warmup + int(int(self.agent.rl_updates) / self.rc.sac.utd) + window, total)

    def grant_credits(self) -> None:
        alive = sorted(a for a, b in self.actors.items() if b.alive)
        if not alive:
            return
        granted_total = sum(b.granted for b in self.actors.values())
        free = self.credit_limit() - granted_total
        if free <= 0:
            return
        share, extra = divmod(free, len(alive))
        for i, actor in enumerate(alive):
            self.actors[actor].granted += share + (1 if i < extra else 0)

    def on_alive(self, key: str, alive: bool) -> None:
        with self._alive_lock:
            self._alive_events.append((key, alive))

    def apply_alive_events(self) -> None:
        with self._alive_lock:
            events, self._alive_events = self._alive_events, []
        for key, alive in events:
            actor = key.rsplit("/", 1)[-1]
            b = self.book(actor)
            b.alive = alive
            if not alive:
                # Credit an actor held when it died is void; it is re-granted to the living.
                b.granted = b.received
                log.info("learner: actor %s gone (%d steps received)", actor, b.received)
            else:
                log.info("learner: actor %s up", actor)

    # ---- evaluation ----------------------------------------------------------------------------------
    def maybe_evaluate(self, final: bool = False) -> None:
        """Start the next due evaluation (one at a time, in a thread) on freshly published weights.

        Publishing first makes the evaluated policy exactly the recorded weights of `version`.
        """
        while self.env_steps >= self.next_eval and self.pretrained:
            self._eval_queue.append(self.next_eval)
            self._last_scheduled = self.next_eval
            self.next_eval += self.rc.train.eval_interval
        if final and self._last_scheduled != self.env_steps:
            self._eval_queue.append(self.env_steps)
            self._last_scheduled = self.env_steps
        if self._eval_queue and (self._eval_thread is None or not self._eval_thread.is_alive()):
            at = self._eval_queue.pop(0)
            self.publish_weights()
            with torch.random.fork_rng(devices=[]):  # building modules draws from the RNG training uses
                policy = make_policy(self.rc, self.obs_dim, self.act_dim)
            policy.load_state_dict(self.agent.policy.state_dict())
            version = self.version
            self._eval_thread = threading.Thread(target=self.run_eval, args=(policy, version, at),
                                                 daemon=True, name="evaluator")
            self._eval_thread.start()

    def run_eval(self, policy, version: int, at_steps: int) -> None:
        act = lambda obs: (policy.act(obs, deterministic=True)[0], 0.0)  # noqa: E731
        returns, lengths = evaluate(act, self.rc.train.env_id, self.rc.train.eval_episodes, self.rc.train.seed + 10_000)
        self.counters.evals += 1
        self.metrics["eval_return"] = float(np.mean(returns))
        self.out.eval(at_steps, version, returns, lengths)

    def finish_evals(self) -> None:
        self.maybe_evaluate(final=True)
        while self._eval_queue or (self._eval_thread is not None and self._eval_thread.is_alive()):
            if self._eval_thread is not None:
                self._eval_thread.join()
            self.maybe_evaluate()

    # ---- the loop -------------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        if self.env_steps < self.rc.train.total_steps:
            return False
        if self.rc.algo == "sac":
            return self.cfg.learner.free_running or self.sac_updates_due() <= 0
        return not self.rollout

    def run(self) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop.set())
        with bus.session_for(self.cfg.bus) as session:
            return self._run(session)

    def _run(self, session) -> int:
        inbox = bus.Inbox(session, wire.transitions_wildcard(self.run_id), capacity=8192)
        alive_sub = bus.watch_alive(session, wire.alive_wildcard(self.run_id, "actor"), self.on_alive)
        token = bus.declare_alive(session, wire.alive_key(self.run_id, "learner", "learner"))
        self.out = Outbox(session, self.run_id)
        try:
            if self.pretrained:
                self.publish_policy()  # resumed: actors get the restored policy at once
            self.marks = LoopMarks(updates_at_weights=int(self.agent.rl_updates), updates_at_ckpt=int(self.agent.rl_updates),
                                   updates_at_metrics=int(self.agent.rl_updates), t_metrics=time.monotonic())
            log.info("learner: run %s, %s-%s on %s, %d env steps", self.run_id, self.rc.algo, self.rc.aux.kind,
                     self.rc.train.env_id, self.rc.train.total_steps)
            while not self.stop.is_set() and not self.done:
                self.step(inbox)
            self.finish(inbox)
        finally:
            inbox.close()
            alive_sub.undeclare()
            self.out.close()
            token.undeclare()
        return 0

    def step(self, inbox: bus.Inbox) -> None:
        """One pass of the loop: ingest, train, publish what is due, grant credits, wait if idle."""
        self.apply_alive_events()
        for key, payload in inbox.drain(256):
            self.ingest(key, payload)
        was_pretrained, updates_before = self.pretrained, int(self.agent.rl_updates)
        worked = self.train()
        self.out.trace(self.core.take_trace())
        updates, marks = int(self.agent.rl_updates), self.marks
        if (self.pretrained and not was_pretrained) or (self.rc.algo == "ppo" and updates > updates_before) or \
                updates - marks.updates_at_weights >= self.cfg.learner.weights_every:
            self.publish_policy()
            marks.updates_at_weights = updates
        if updates - marks.updates_at_ckpt >= self.cfg.learner.checkpoint_every:
            self.checkpoint()
            marks.updates_at_ckpt = updates
        before = {a: b.granted for a, b in self.actors.items()}
        self.grant_credits()
        now = time.monotonic()
        if any(b.granted != before.get(a) for a, b in self.actors.items()) or now - marks.t_credits > 0.5:
            self.out.credits(self.actors, self.rollout_version)
            marks.t_credits = now
        self.maybe_evaluate()
        if now - marks.t_metrics >= self.cfg.learner.metrics_interval_s:
            self.last_update_rate = (updates - marks.updates_at_metrics) / (now - marks.t_metrics)
            self.out.metrics(self.metric_values(self.last_update_rate, inbox))
            marks.t_metrics, marks.updates_at_metrics = now, updates
        if not worked:
            item = inbox.get(timeout=0.02)
            if item is not None:
                self.ingest(*item)

    def finish(self, inbox: bus.Inbox) -> None:
        """Last evaluations, final weights and checkpoint, the final hash in the trace, then stop everyone."""
        self.finish_evals()
        self.publish_weights()
        self.checkpoint()
        self.core.trace.append(["final", state_hash(self.agent)])
        self.out.trace(self.core.take_trace())
        self.out.metrics(self.metric_values(self.last_update_rate, inbox))
        reason = "interrupted" if self.stop.is_set() else "step budget reached"
        self.out.stop(reason)
        time.sleep(0.5)  # let the stop message leave before the session closes
        log.info("learner: %s at %d env steps, %d updates; checkpoint %s; seq gaps %d, duplicates %d, "
                 "rejected %d, over credit %d, stale %d", reason, self.env_steps, int(self.agent.rl_updates),
                 self.ckpt_path, sum(b.gaps for b in self.actors.values()),
                 sum(b.duplicates for b in self.actors.values()), self.rejects.total, self.counters.over_credit,
                 self.counters.stale)

    # ---- publishing ----------------------------------------------------------------------------------
    def publish_weights(self) -> None:
        self.version += 1
        self.version_updates[self.version] = int(self.agent.rl_updates)
        self.out.weights(weights_message(self.agent, self.out.stamp("weights"), self.version, self.env_steps))

    def publish_policy(self) -> None:
        """Weights after pre-training or an RL update (evaluations republish without one)."""
        self.publish_weights()
        if self.rc.algo == "ppo":
            self.rollout_version = self.version

    def metric_values(self, updates_per_s: float, inbox: bus.Inbox) -> dict[str, float]:
        values: dict[str, float] = {k: float(v) for k, v in self.metrics.items() if np.isfinite(v)}
        values.update({"env_steps": self.env_steps, "rl_updates": int(self.agent.rl_updates),
                       "aux_updates": int(self.agent.aux.updates), "updates_per_s": updates_per_s,
                       "policy_version": self.version, "replay_size": len(self.buffer), "inbox": inbox.qsize(),
                       "inbox_dropped": inbox.dropped, "gaps": sum(b.gaps for b in self.actors.values()),
                       "duplicates": sum(b.duplicates for b in self.actors.values()),
                       "over_credit": self.counters.over_credit, "stale": self.counters.stale,
                       "wrong_sender": self.counters.wrong_sender, "actors_alive": sum(b.alive for b in self.actors.values())})
        values.update({f"rejected_{k}": v for k, v in self.rejects.counts().items()})
        return values

