"""Each wire message declares its fields once, on its class, and encodes to the same bytes as before.

``tests/data/wire_golden.msgpack`` holds the payloads of ``golden_messages()`` as encoded before the codec
derived its fields from the message classes (a msgpack list of bin, in ``golden_messages()``'s order):
recordings made before must decode, and a re-encoding must reproduce them byte for byte.
"""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from services.protocol import codec, messages

pytestmark = pytest.mark.quick

GOLDEN = Path(__file__).resolve().parent / "data" / "wire_golden.msgpack"


def golden_messages() -> list:
    """One fixed message of every type (two TransitionBatches: with and without log-probs)."""
    def head(seq: int) -> messages.Header:
        return messages.Header(run="run-1", sender="actor-0", seq=seq, t=1700000000.25)

    rows = np.arange(6, dtype=np.float32).reshape(3, 2)
    batch = dict(policy_version=-1, first_step=9, obs=rows, act=rows[:, :1] / 8, rew=np.array([1.0, -2.0, 0.5]),
                 next_obs=rows + 1, terminated=np.array([False, False, True]), truncated=np.zeros(3, bool),
                 episode=np.array([4, 4, 4]))
    return [
        messages.TransitionBatch(head(0), **batch),
        messages.TransitionBatch(head(1), **batch, logp=np.array([-0.5, -1.0, -1.5])),
        messages.Weights(head(2), version=3, updates=40, env_steps=500, obs_dim=2, act_dim=1, algo="sac",
                         aux="spf", tensors={"actor.net.0.weight": rows, "actor.net.0.bias": rows[0]}),
        messages.Credits(head(3), actor="actor-0", granted=256, received_seq=7, received_steps=192, min_version=2),
        messages.Episode(head(4), ret=-123.5, length=200, policy_version=3, env_steps=1000),
        messages.Metrics(head(5), values={"loss/critic": 0.25, "queue": 3}),
        messages.Eval(head(6), env_steps=5000, policy_version=4, returns=[-150.0, -160.5], lengths=[200, 200]),
        messages.Control(head(7), command="stop", reason="done"),
        messages.Trace(head(8), ops=[["ingest", "actor-0", 0, "ab12"], ["sac", 4], ["final", "cd34"]]),
        messages.RunConfigMessage(head(9), config={"service": {"run": "run-1"}, "resolved": {"seed": 1}}),
    ]


def golden_payloads() -> list[bytes]:
    return msgpack.unpackb(GOLDEN.read_bytes(), raw=False)


def test_golden_messages_cover_every_message_type():
    assert {type(msg) for msg in golden_messages()} == set(codec.SPECS)


def test_every_message_type_encodes_to_the_bytes_it_encoded_to_before():
    for msg, payload in zip(golden_messages(), golden_payloads(), strict=True):
        assert codec.encode(msg) == payload, f"{type(msg).__name__} no longer encodes as before"


def test_payloads_encoded_before_decode_and_reencode_byte_for_byte():
    for msg, payload in zip(golden_messages(), golden_payloads(), strict=True):
        decoded = codec.decode(payload, type(msg), run="run-1")
        assert codec.encode(decoded) == payload


if __name__ == "__main__":  # writes the golden file: only ever from the codec the recordings were made with
    GOLDEN.write_bytes(msgpack.packb([codec.encode(msg) for msg in golden_messages()], use_bin_type=True))
