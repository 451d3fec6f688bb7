"""Each wire message declares its fields once, on its class, and encodes to the same bytes as before.

``tests/data/wire_golden.msgpack`` holds the payloads of ``golden_messages()`` as encoded before the codec
derived its fields from the message classes (a msgpack list of bin, in ``golden_messages()``'s order):
recordings made before must decode, and a re-encoding must reproduce them byte for byte.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest

from services.protocol import codec, messages, wire_types

pytestmark = pytest.mark.quick

GOLDEN = Path(__file__).resolve().parent / "data" / "wire_golden.msgpack"
WIRE_MD = Path(__file__).resolve().parents[1] / "docs" / "wire.md"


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


def markdown_table_rows(text: str) -> list[list[str]]:
    """The rows of the first markdown table in ``text`` (header and separator left out), as cells with
    escaped pipes (``\\|``) restored."""
    table = list(itertools.takewhile(lambda line: line.startswith("|"), text[text.index("\n|") + 1:].splitlines()))
    return [[cell.strip().replace("\\|", "|") for cell in re.split(r"(?<!\\)\|", row)[1:-1]] for row in table[2:]]


def documented_fields(rows: list[list[str]]) -> list[tuple[str, str]]:
    """(field, type) per field a table documents, in order: a row may name several fields (`obs_dim`,
    `act_dim`); the type is written without its range (``>= 0``) or shape (``[n, D]``)."""
    out = []
    for names, type_text, *_ in rows:
        bare_type = re.sub(r" \[[^\]]*\]| >= -?\d+", "", type_text)
        out.extend((name, bare_type) for name in re.findall(r"`([^`]+)`", names))
    return out


def documented_messages() -> dict[str, tuple[str, list[tuple[str, str]]]]:
    """docs/wire.md's ``### Name (`tag`), on `stream...``` sections: tag -> (stream, its table's fields)."""
    text = WIRE_MD.read_text()
    sections = re.split(r"^### ", text[text.index("\n## Messages\n"):].split("\n## ", 2)[1], flags=re.M)[1:]
    out = {}
    for section in sections:
        tag, stream = re.match(r"\w+ \(`(\w+)`\), on `([\w]+)", section).groups()
        out[tag] = (stream, documented_fields(markdown_table_rows(section)))
    return out


def test_wire_md_header_table_names_the_header_fields_in_order():
    layout = WIRE_MD.read_text().split("\n## Message layout\n")[1]
    assert [name for name, _ in documented_fields(markdown_table_rows(layout))] == list(codec.HEADER_KEYS)


def test_wire_md_key_table_names_the_message_type_of_every_stream():
    rows = markdown_table_rows(WIRE_MD.read_text().split("\n## Key space\n")[1])
    documented = {re.match(r"`spf/<run>/(\w+)", key).group(1): re.findall(r"\(`(\w+)`\)", message)
                  for key, _, message in rows}
    assert {stream: tags for stream, tags in documented.items() if tags} \
        == {stream: [cls.TYPE] for stream, cls in codec.STREAM_TYPES.items()}


def test_wire_md_documents_every_message_with_the_fields_the_codec_encodes_in_order():
    documented = documented_messages()
    assert sorted(documented) == sorted(spec.cls.TYPE for spec in codec.REGISTRY)
    for spec in codec.REGISTRY:
        stream, fields = documented[spec.cls.TYPE]
        assert stream == spec.stream, f"docs/wire.md puts {spec.cls.TYPE} on {stream}, the registry on {spec.stream}"
        declared = [(name, kind.doc) for name, kind in wire_types.body_fields(spec.cls)]
        assert fields == declared, f"docs/wire.md's {spec.cls.TYPE} table disagrees with {spec.cls.__name__}"


def test_wire_md_types_are_those_of_the_recorders_json_schemas():
    kind_of_doc = {kind.doc: kind for kind in wire_types.KINDS}
    documented = documented_messages()
    for cls, schema in codec.JSON_SCHEMAS.items():
        extras = [name for name, _, _ in codec.SPECS[cls].json_extras]
        properties = {name: kind_of_doc[doc].json for name, doc in documented[cls.TYPE][1]}
        assert [name for name in schema["properties"] if name not in codec.HEADER_JSON and name not in extras] \
            == list(properties)
        assert all(schema["properties"][name] == json for name, json in properties.items()), cls.__name__


if __name__ == "__main__":  # writes the golden file: only ever from the codec the recordings were made with
    GOLDEN.write_bytes(msgpack.packb([codec.encode(msg) for msg in golden_messages()], use_bin_type=True))
