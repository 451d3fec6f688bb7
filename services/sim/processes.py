"""The simulated processes: the real learner and actor roles on the simulated network, and an attacker.

Each process wires its role exactly as its Zenoh shell does (`learner.process.transport_ports`,
`actor.process.transport_ports`), on a `SimTransport`, and runs its loop as events of the scheduler: a role's
step takes virtual time (an env step, an update), and a role with nothing to do sleeps until a message reaches
it or its own poll timeout passes (the real loops' 20 ms and 200 ms waits), never in real time.
"""
from __future__ import annotations

import contextlib
import logging
from typing import Callable, Protocol

import numpy as np

from services.actor import role as actor_role
from services.actor.credits import CreditState
from services.actor.process import transport_ports as actor_ports
from services.learner.process import transport_ports as learner_ports
from services.learner.role import Learner
from services.protocol import codec, keys, messages
from services.protocol.transport import Presence
from services.settings import ServiceConfig

from .network import ZENOH_LEASE_S, Node, Scheduler, SimNetwork, SimTransport
from .spec import SimSpec


class SimWorld(Protocol):
    """What the simulated processes and the invariants' watch read and call of the world (`world.SimWorld`)."""

    run: str
    spec: SimSpec
    sched: Scheduler
    net: SimNetwork
    attacker_sent: int
    learner: "LearnerProcess | None"
    lives: int
    done: bool

    def service_config(self, resume: bool = False, actor_id: str = "") -> ServiceConfig: ...

    def take_slow_update(self) -> float: ...

    def learner_finished(self, learner: "LearnerProcess") -> None: ...

    def check_learner(self, learner: "LearnerProcess") -> None: ...

log = logging.getLogger("spf.sim")


class SimInbox:
    """The learner's transitions inbox on the simulated network: a list, never waiting (the scheduler is the clock)."""

    def __init__(self, transport: SimTransport, key_expr: str):
        self.items: list[tuple[str, bytes]] = []
        self.dropped = 0
        self._sub = transport.subscribe(key_expr, lambda key, payload: self.items.append((key, payload)))

    def drain(self, max_items: int | None = None) -> list[tuple[str, bytes]]:
        n = len(self.items) if max_items is None else min(max_items, len(self.items))
        out, self.items = self.items[:n], self.items[n:]
        return out

    def get(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        return self.items.pop(0) if self.items else None

    def qsize(self) -> int:
        return len(self.items)

    def close(self) -> None:
        self._sub.undeclare()


class SimPresence(Presence):
    """Presence that answers at once: virtual time does not pass inside a call."""

    def wait_gone(self, keys: Callable[[str], bool], timeout: float) -> bool:
        return not any(keys(k) for k in self.up())


class Process:
    """One process on the network: a node, a clock (virtual time plus its own jumps) and a loop of step events."""

    def __init__(self, world: "SimWorld", name: str):
        self.world, self.name = world, name
        self.transport = world.net.transport(name)
        self.node: Node = self.transport.node
        self.node.wake = self.wake
        self.clock_offset = 0.0
        self.gen = 0  # a step event of an older generation is stale (superseded by a wake)
        self.next_at = float("inf")
        self.stack = contextlib.ExitStack()

    def clock(self) -> float:
        return self.world.sched.t + self.clock_offset

    def schedule(self, dt: float) -> None:
        self.gen += 1
        gen, self.next_at = self.gen, self.world.sched.t + dt
        self.world.sched.after(dt, lambda: self.run_step(gen))

    def wake(self) -> None:
        if self.node.up and self.next_at > self.world.sched.t + 1e-3:
            self.schedule(1e-4)

    def run_step(self, gen: int) -> None:
        if gen != self.gen or not self.node.up:
            return
        if self.node.paused_until > self.world.sched.t:
            self.schedule(self.node.paused_until - self.world.sched.t)
            return
        self.step()

    def step(self) -> None:
        raise NotImplementedError

    def pause(self, duration: float) -> None:
        """Run nothing for ``duration``; past Zenoh's lease the router drops the session meanwhile."""
        net, now = self.world.net, self.world.sched.t
        self.node.paused_until = now + duration
        self.world.sched.note(f"{self.name} paused for {duration:.2f} s")
        if duration > ZENOH_LEASE_S:
            self.world.sched.after(ZENOH_LEASE_S, lambda: net.disconnect(self.node))
        self.world.sched.after(duration, lambda: net.reconnect(self.node))  # also after a router restart meanwhile

    def kill(self) -> None:
        self.world.net.kill(self.node)


class LearnerProcess(Process):
    def __init__(self, world: "SimWorld", resume: bool, life: int):
        super().__init__(world, f"learner#{life}")
        self.learner = Learner(world.service_config(resume=resume))
        self.restored = {a: b.received for a, b in self.learner.ledger.actors.items()}
        inbox = SimInbox(self.transport, keys.transitions_wildcard(world.run))
        ports = self.stack.enter_context(learner_ports(self.transport, self.learner, inbox, self.clock, SimPresence))
        self.learner.begin(ports)
        apply = self.learner.trainer.apply
        self.learner.trainer.apply = lambda op: (apply(op), self.spend(op))  # the cost model of an update
        self.finished = False
        self.schedule(0.0)

    def spend(self, op) -> None:
        """An update takes virtual time: the roles' clocks read after it see it (a slow update, seconds)."""
        slow = self.world.take_slow_update()
        self.world.sched.t += slow + self.world.spec.update_cost_s * getattr(op, "n", 1)

    def step(self) -> None:
        learner = self.learner
        if learner.stop.is_set() or learner.done:
            learner.finish()
            self.finished = True
            self.world.learner_finished(self)
            return
        learner.step()
        self.world.check_learner(self)
        self.schedule(self.world.sched.rng.uniform(0.002, 0.02))


class ActorProcess(Process):
    def __init__(self, world: "SimWorld", actor_id: str, incarnation: int):
        super().__init__(world, f"actor-{actor_id}#{incarnation}")
        self.actor = actor_role.Actor(world.service_config(actor_id=actor_id))
        self.ports = self.stack.enter_context(actor_ports(self.transport, self.actor, self.clock))
        self.actor.ports = self.ports
        self.actor.fetch_weights(timeout=0.0)
        self.actor.begin(self.ports)
        self.done = False
        self.leave_by: float | None = None
        self.schedule(0.0)

    def step(self) -> None:
        actor = self.actor
        if actor.stop.is_set():
            self.leave()
            return
        wait = actor.step()
        if wait is actor_role.Wait.NOTHING:
            self.schedule(self.world.spec.step_cost_s)
            return
        if wait is actor_role.Wait.WEIGHTS and self.clock() - actor.waiting_since > actor_role.FETCH_WEIGHTS_AFTER_S:
            actor.fetch_weights(timeout=1.0)
        self.schedule(0.2)  # the real loop's wait for credit (or weights), cut short by a delivery

    def leave(self) -> None:
        """A clean stop, as `actor_role.finish` does it, its wait for the learner's answer in virtual time: the last
        partial batches go out, then (answered, or after ``leave_timeout_s``) the role finishes and its session
        undeclares its tokens and subscriptions."""
        actor = self.actor
        if self.done:
            return
        if self.leave_by is None:
            self.leave_by = self.world.sched.t + actor.cfg.actor.leave_timeout_s
            actor_role.send_last_batches(actor)
        if not actor_role.leave_answered(actor) and self.world.sched.t < self.leave_by:
            self.schedule(0.05)
            return
        actor.run_stopped = True  # the role's own wait for the answer is over (it came, or the time is up)
        actor_role.finish(actor)
        self.done = True
        self.stack.close()
        self.node.up = False
        self.world.sched.note(f"{self.name} left")


class Attacker(Process):
    """One identity with ``streams`` names, spending each grant at once on plausible batches; its behaviour:
    greedy (only that), silent (tokens that never send), one_shot (a name used for one batch, then dropped),
    fast_cycle / slow_cycle (its tokens go and come back every 0.8 s / past the lease), forger (before each batch,
    one beyond its grant and one at a seq it cannot have reached)."""

    def __init__(self, world: "SimWorld", behaviour: str, streams: list[str], obs_dim: int, act_dim: int):
        super().__init__(world, f"attacker-{behaviour}")
        self.behaviour, self.streams, self.dims = behaviour, streams, (obs_dim, act_dim)
        self.credits = {s: CreditState() for s in streams}
        self.publishers = {s: self.transport.publisher(keys.transitions_key(world.run, s)) for s in streams}
        self.tokens: dict[str, object] = {}
        self.rng = np.random.default_rng(world.spec.seed)
        for s in streams:
            self.transport.subscribe(keys.credits_key(world.run, s), self.on_credits)
            self.token_up(s)
        self.used: set[str] = set()
        self.schedule(0.0)

    def token_up(self, stream: str) -> None:
        if stream not in self.tokens:
            self.tokens[stream] = self.transport.declare_alive(keys.alive_key(self.world.run, keys.ACTOR_ROLE, stream))

    def token_down(self, stream: str) -> None:
        token = self.tokens.pop(stream, None)
        if token is not None:
            token.undeclare()

    def on_credits(self, key: str, payload: bytes) -> None:
        msg = codec.decode(payload, messages.Credits, self.world.run)
        state = self.credits.get(msg.actor)
        if state is None or self.behaviour == "silent" or msg.actor not in self.tokens:
            return
        state.on_credits(msg)
        if state.last_seq is None:
            state.start()
        state.resync()
        n = state.granted - state.sent_steps
        if n > 0 and not (self.behaviour == "one_shot" and msg.actor in self.used):
            if self.behaviour == "forger":  # first what the ledger must refuse: beyond the grant, an unreachable seq
                self.publish(msg.actor, state.last_seq + 1, n + 1, state.sent_steps)
                self.publish(msg.actor, state.last_seq + n + 2, 1, state.sent_steps)
            self.send(msg.actor, state, min(n, 4096))

    def send(self, stream: str, state: CreditState, n: int) -> None:
        seq = state.last_seq + 1
        state.sent(n, seq)
        self.publish(stream, seq, n, state.sent_steps - n)
        self.world.attacker_sent += n
        if self.behaviour == "one_shot":
            self.used.add(stream)
            self.token_down(stream)

    def publish(self, stream: str, seq: int, n: int, first_step: int) -> None:
        obs = self.rng.uniform(-1, 1, (n + 1, self.dims[0])).astype(np.float32)
        batch = messages.TransitionBatch(messages.Header(self.world.run, stream, seq, 0.0), policy_version=-1,
                                         first_step=first_step, obs=obs[:-1],
                                         act=self.rng.uniform(-1, 1, (n, self.dims[1])).astype(np.float32),
                                         rew=self.rng.uniform(-1, 0, n).astype(np.float32), next_obs=obs[1:],
                                         terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
                                         episode=np.zeros(n, np.int64))
        self.publishers[stream].put(codec.encode(batch))

    def step(self) -> None:
        if self.behaviour in ("fast_cycle", "slow_cycle"):
            up, down = (0.5, 0.3) if self.behaviour == "fast_cycle" else (2.0, 11.0)
            cycling_down = any(s in self.tokens for s in self.streams)
            for s in self.streams:
                (self.token_down if cycling_down else self.token_up)(s)
            self.schedule(down if cycling_down else up)
