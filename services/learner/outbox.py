"""The learner's side of the bus: every key it publishes on, one header Stamper per key (on any `Transport`)."""
from __future__ import annotations

import threading

from services.protocol import codec, keys, messages
from services.protocol.transport import Transport


class Outbox:
    """Publishers for weights (latest value served to late joiners), metrics, eval, control, trace, credits."""

    def __init__(self, transport: Transport, run: str):
        self.transport, self.run = transport, run
        self._weights = transport.serve_latest(keys.weights_key(run))
        self._config = transport.serve_latest(keys.config_key(run))
        self._metrics = transport.publisher(keys.metrics_key(run, keys.LEARNER_SERVICE))
        self._eval = transport.publisher(keys.eval_key(run))
        self._control = transport.publisher(keys.control_key(run))
        self._trace = transport.publisher(keys.trace_key(run))
        self._credits: dict[str, object] = {}
        self._lock = threading.Lock()  # the evaluator thread stamps "eval" while the loop stamps the rest
        self._stamps: dict[str, messages.Stamper] = {}

    def stamp(self, stream: str) -> messages.Header:
        """The next header on one of the learner's keys (``"credits/<actor>"`` for a credits key)."""
        with self._lock:
            stamper = self._stamps.get(stream)
            if stamper is None:
                stamper = self._stamps[stream] = messages.Stamper(self.run, keys.LEARNER_SERVICE)
        return stamper()

    def weights(self, msg: messages.Weights) -> None:
        self._weights.put(codec.encode(msg))

    def run_config(self, config: dict) -> None:
        """The resolved run config, published once and served to late joiners (the recorder)."""
        self._config.put(codec.encode(messages.RunConfigMessage(self.stamp("config"), config=config)))

    def metrics(self, values: dict[str, float]) -> None:
        self._metrics.put(codec.encode(messages.Metrics(self.stamp("metrics"), values=values)))

    def eval(self, at: int, version: int, returns: list[float], lengths: list[int]) -> None:
        self._eval.put(codec.encode(messages.Eval(self.stamp("eval"), env_steps=at, policy_version=version,
                                             returns=[float(r) for r in returns], lengths=[int(x) for x in lengths])))

    def trace(self, ops: list) -> None:
        if ops:
            self._trace.put(codec.encode(messages.Trace(self.stamp("trace"), ops=ops)))

    def credits(self, grants: list[messages.Credits]) -> None:
        for msg in grants:
            if msg.actor not in self._credits:
                self._credits[msg.actor] = self.transport.publisher(keys.credits_key(self.run, msg.actor))
            self._credits[msg.actor].put(codec.encode(msg))

    def credit_header(self, actor: str) -> messages.Header:
        return self.stamp(f"credits/{actor}")

    def stop(self, reason: str) -> None:
        self._control.put(codec.encode(messages.Control(self.stamp("control"), command="stop", reason=reason)))

    def close(self) -> None:
        self._config.close()
        self._weights.close()
