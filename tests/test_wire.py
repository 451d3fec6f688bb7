"""The wire format: every message round-trips, every malformation is rejected with its kind."""

from __future__ import annotations

import logging
import threading
import tracemalloc

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.protocol import codec, errors, keys, messages, refusals
from services.protocol.errors import WireError

RUN = "run-1"


def header(seq: int = 0, run: str = RUN, sender: str = "actor-0") -> messages.Header:
    return messages.Header(run=run, sender=sender, seq=seq, t=1700000000.25)


def transition_batch(n: int = 64, obs_dim: int = 17, act_dim: int = 6, logp: bool = False,
                     seq: int = 0) -> messages.TransitionBatch:
    rng = np.random.default_rng(seq)
    return messages.TransitionBatch(
        header=header(seq),
        policy_version=3,
        first_step=seq * n,
        obs=rng.normal(size=(n, obs_dim)),
        act=rng.uniform(-1, 1, size=(n, act_dim)),
        rew=rng.normal(size=n),
        next_obs=rng.normal(size=(n, obs_dim)),
        terminated=rng.random(n) < 0.05,
        truncated=np.zeros(n, bool),
        episode=np.repeat(np.arange(4), n // 4),
        logp=rng.normal(size=n) if logp else None,
    )


def weights() -> messages.Weights:
    return messages.Weights(
        header=header(sender="learner"), version=7, updates=700, env_steps=7000, obs_dim=17, act_dim=6,
        algo="sac", aux="spf",
        tensors={"actor.0.weight": np.ones((256, 17), np.float32), "actor.0.bias": np.zeros(256, np.float32)},
    )


def every_message() -> list:
    return [
        transition_batch(),
        transition_batch(logp=True),
        weights(),
        messages.Credits(header(sender="learner"), actor="actor-0", granted=1024, received_seq=-1,
                     received_steps=128, min_version=3),
        messages.Episode(header(), ret=-12.5, length=1000, policy_version=-1, env_steps=1000),
        messages.Metrics(header(sender="learner"), values={"loss/critic": 0.25, "updates": 10}),
        messages.Eval(header(sender="evaluator"), env_steps=5000, policy_version=4, returns=[1.0, 2.5],
                  lengths=[1000, 1000]),
        messages.Control(header(sender="launcher"), command="stop", reason="user pressed Ctrl-C"),
        trace(),
    ]


def trace() -> messages.Trace:
    return messages.Trace(header(sender="learner"), ops=[
        ["ingest", "actor-0", 3, "0123456789abcdef"], ["ingest", "actor-0", 4], ["pretrain", 5], ["sac", 2],
        ["aux", 1], ["ppo", [["actor-0", 3, "0123456789abcdef"], ["actor-1", 4]]], ["final", "ab" * 32]])


def raw(msg) -> dict:
    """The msgpack map of a message, to be tampered with."""
    return msgpack.unpackb(codec.encode(msg), raw=False)


def pack(value) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def rejection_kind(payload: bytes, expected_type=messages.TransitionBatch, run: str | None = RUN) -> str:
    with pytest.raises(WireError) as info:
        codec.decode(payload, expected_type, run)
    return info.value.kind


def assert_same_message(a, b) -> None:
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
        elif isinstance(x, dict) and x and isinstance(next(iter(x.values())), np.ndarray):
            assert x.keys() == y.keys()
            for key in x:
                assert np.array_equal(x[key], y[key]) and x[key].dtype == y[key].dtype, key
        else:
            assert x == y, name


def test_keys_follow_the_documented_key_space():
    assert keys.transitions_key(RUN, "actor-0") == "spf/run-1/transitions/actor-0"
    assert keys.weights_key(RUN) == "spf/run-1/weights"
    assert keys.credits_key(RUN, "a_1") == "spf/run-1/credits/a_1"
    assert keys.episodes_key(RUN, "a") == "spf/run-1/episodes/a"
    assert keys.metrics_key(RUN, "learner") == "spf/run-1/metrics/learner"
    assert keys.eval_key(RUN) == "spf/run-1/eval"
    assert keys.control_key(RUN) == "spf/run-1/control"
    assert keys.alive_key(RUN, "actor", "0") == "spf/run-1/alive/actor/0"
    assert keys.run_wildcard(RUN) == "spf/run-1/**"
    assert keys.transitions_wildcard(RUN) == "spf/run-1/transitions/*"
    assert keys.alive_wildcard(RUN, "actor") == "spf/run-1/alive/actor/*"


def test_parse_key_inverts_every_key_function():
    assert keys.parse_key(keys.transitions_key(RUN, "actor-0")) == (RUN, "transitions", "actor-0")
    assert keys.parse_key(keys.weights_key(RUN)) == (RUN, "weights", None)
    assert keys.parse_key(keys.metrics_key(RUN, "learner")) == (RUN, "metrics", "learner")
    assert keys.parse_key(keys.control_key(RUN)) == (RUN, "control", None)
    assert keys.parse_key(keys.alive_key(RUN, "actor", "3")) == (RUN, "alive", "actor/3")
    assert codec.message_type_for_key(keys.episodes_key(RUN, "a")) is messages.Episode
    assert codec.message_type_for_key("spf/run-1/unknown") is None


def test_every_stream_of_the_key_grammar_carries_exactly_one_registered_message_type():
    """keys.py alone says which streams exist and which end in an id; the codec's registry must give
    each of them one message type, and no other stream."""
    streams = keys.STREAMS_WITH_ID + keys.STREAMS_WITHOUT_ID
    assert sorted(spec.stream for spec in codec.REGISTRY) == sorted(streams) and len(set(streams)) == len(streams)
    assert keys.ALIVE_STREAM not in codec.STREAM_TYPES  # liveliness tokens carry no message


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "run 1", "é", "x" * 65, "$*"])
def test_invalid_names_are_refused_with_a_clear_error(bad):
    with pytest.raises(ValueError, match="letters, digits"):
        keys.transitions_key(RUN, bad)
    with pytest.raises(ValueError):
        keys.run_prefix(bad)


@pytest.mark.parametrize("key", ["spf", "spf/run-1", "other/run-1/weights", "spf/run-1/weights/x",
                                 "spf/run-1/transitions", "spf/run-1/alive/actor", "spf/r*/eval"])
def test_parse_key_refuses_what_is_not_an_spf_key(key):
    with pytest.raises(ValueError):
        keys.parse_key(key)


@pytest.mark.parametrize("msg", every_message(), ids=lambda m: type(m).__name__)
def test_every_message_type_round_trips(msg):
    decoded = codec.decode(codec.encode(msg), type(msg), RUN)
    assert_same_message(msg, decoded)
    assert decoded.header.v == messages.SCHEMA_VERSION


def test_decoded_arrays_view_the_payload_and_are_read_only():
    batch = codec.decode(codec.encode(transition_batch()), messages.TransitionBatch, RUN)
    assert batch.obs.dtype == np.float32 and batch.episode.dtype == np.int64 and batch.terminated.dtype == bool
    assert not batch.obs.flags.writeable and not batch.obs.flags.owndata


def test_construction_coerces_float64_observations_to_float32():
    batch = transition_batch()
    assert batch.obs.dtype == np.float32 and batch.n == 64


def test_decode_with_run_none_accepts_any_run():
    msg = messages.Episode(header(run="other"), ret=1.0, length=1, policy_version=0, env_steps=1)
    assert codec.decode(codec.encode(msg), messages.Episode, None).header.run == "other"


def test_stamper_counts_seq_from_zero_per_stream():
    stamp = messages.Stamper(RUN, "actor-0")
    seqs = [stamp().seq for _ in range(3)]
    assert seqs == [0, 1, 2]
    assert messages.Stamper(RUN, "actor-0", start_seq=10)().seq == 10


@pytest.mark.parametrize("payload", [b"\xc1", b"hello world", pack(42), pack([1, 2]), pack("x"),
                                     codec.encode(transition_batch()) + b"\x00"])
def test_not_a_msgpack_map_is_malformed(payload):
    assert rejection_kind(payload) == "malformed"


def test_every_proper_prefix_of_a_message_is_truncated():
    payload = codec.encode(messages.Credits(header(), actor="actor-0", granted=5, received_seq=2))
    for cut in range(len(payload)):
        assert rejection_kind(payload[:cut], messages.Credits) == "truncated", cut


def test_a_batch_cut_inside_its_array_data_is_truncated():
    payload = codec.encode(transition_batch())
    for cut in (len(payload) // 3, len(payload) // 2, len(payload) - 1):
        assert rejection_kind(payload[:cut]) == "truncated"


def test_another_schema_version_is_rejected_as_version():
    m = raw(transition_batch())
    m["v"] = messages.SCHEMA_VERSION + 1
    assert rejection_kind(pack(m)) == "version"


def test_another_run_is_rejected_as_run():
    assert rejection_kind(codec.encode(transition_batch()), run="run-2") == "run"


def test_a_key_is_in_a_run_only_when_its_run_chunk_is_that_run():
    """What Zenoh hands a `spf/<run>/**` subscriber also includes keys that merely intersect it."""
    assert keys.in_run(keys.transitions_key("run-1", "0"), "run-1") and keys.in_run("spf/run-1/transitions/*", "run-1")
    for key in ("spf/*/transitions/0", "spf/**", "spf/run-2/control", "spf/run-1", "other/run-1/control",
                "spf/run-1$*/control"):
        assert not keys.in_run(key, "run-1"), key


@pytest.mark.parametrize("tamper", [
    lambda m: m.pop("seq"),
    lambda m: m.pop("logp"),
    lambda m: m.update(extra=1),
    lambda m: m.update(seq=1.0),
    lambda m: m.update(seq=True),
    lambda m: m.update(seq=-1),
    lambda m: m.update(t="now"),
    lambda m: m.update(sender="a/b"),
    lambda m: m.update(type="weights"),
    lambda m: m.update(policy_version="3"),
    lambda m: m.update(obs=[1.0, 2.0]),
    lambda m: m["obs"].update(dtype="<f2"),
    lambda m: m["obs"].update(dtype=">f4"),
    lambda m: m["obs"].update(dtype="<f8"),
    lambda m: m["obs"].update(data="text"),
    lambda m: m["obs"].update(shape=[64, -17]),
    lambda m: m["obs"].update(shape=[64.0, 17]),
    lambda m: m["obs"].pop("shape"),
    lambda m: m["terminated"].update(data=b"\x02" * 64),
])
def test_missing_extra_or_wrong_typed_fields_are_malformed(tamper):
    m = raw(transition_batch())
    tamper(m)
    assert rejection_kind(pack(m)) == "malformed"


@pytest.mark.parametrize("ops", [
    "ingest", [["ingest", "actor-0"]], [["ingest", "actor/0", 1]], [["ingest", "actor-0", -1]],
    [["ingest", "actor-0", 1.0]], [["ingest", "actor-0", 1, ""]], [["ingest", "actor-0", 1, 7]],
    [["ingest", "actor-0", 1, "d" * 65]], [["ingest", "actor-0", 1, "d", "e"]], [["sac"]], [["sac", -2]],
    [["sac", True]], [["aux", 1, -2]], [["aux", 1, 2, 3]], [["bogus", 1]], [[]],
    [["ppo", "actor-0"]], [["ppo", [["actor-0"]]]], [["ppo", [["actor-0", -1]]]], [["final", ""]],
    [["final", "x" * 65]], [["final", 3]], [[["sac"], 1]],
])
def test_trace_ops_with_wrong_names_or_arguments_are_malformed(ops):
    m = raw(trace())
    m["ops"] = ops
    assert rejection_kind(pack(m), messages.Trace) == "malformed"


def test_unknown_control_command_is_malformed():
    m = raw(messages.Control(header(), command="stop"))
    m["command"] = "reboot"
    assert rejection_kind(pack(m), messages.Control) == "malformed"


@pytest.mark.parametrize("tamper", [
    lambda m: m["obs"].update(data=m["obs"]["data"][:-4]),
    lambda m: m["obs"].update(shape=[64, 16]),
    lambda m: m["obs"].update(shape=[64 * 17]),
    lambda m: m.update(act=m["act"] | {"shape": [32, 12]}),
    lambda m: m.update(rew=m["rew"] | {"shape": [32], "data": m["rew"]["data"][:128]}),
    lambda m: m.update(next_obs=m["next_obs"] | {"shape": [17, 64]}),
])
def test_inconsistent_shapes_are_rejected_as_shape(tamper):
    m = raw(transition_batch())
    tamper(m)
    assert rejection_kind(pack(m)) == "shape"


def test_eval_with_more_returns_than_lengths_is_shape():
    m = raw(messages.Eval(header(), env_steps=1, policy_version=0, returns=[1.0], lengths=[5]))
    m["returns"] = [1.0, 2.0]
    assert rejection_kind(pack(m), messages.Eval) == "shape"


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_in_an_array_is_nonfinite(value):
    m = raw(transition_batch())
    obs = np.frombuffer(m["obs"]["data"], np.float32).copy()
    obs[5] = value
    m["obs"]["data"] = obs.tobytes()
    assert rejection_kind(pack(m)) == "nonfinite"


@pytest.mark.parametrize("msg, field, value", [
    (messages.Episode(header(), ret=1.0, length=1, policy_version=0, env_steps=1), "ret", float("nan")),
    (messages.Metrics(header(), values={"loss": 1.0}), "values", {"loss": float("inf")}),
    (messages.Eval(header(), env_steps=1, policy_version=0, returns=[1.0], lengths=[1]), "returns", [float("-inf")]),
    (messages.Credits(header(), actor="a", granted=1, received_seq=0), "t", float("nan")),
])
def test_nan_or_inf_in_a_scalar_is_nonfinite(msg, field, value):
    m = raw(msg)
    m[field] = value
    assert rejection_kind(pack(m), type(msg)) == "nonfinite"


def test_nonfinite_weights_are_nonfinite():
    m = raw(weights())
    tensor = np.frombuffer(m["tensors"]["actor.0.bias"]["data"], np.float32).copy()
    tensor[0] = np.nan
    m["tensors"]["actor.0.bias"]["data"] = tensor.tobytes()
    assert rejection_kind(pack(m), messages.Weights) == "nonfinite"


@pytest.mark.parametrize("shape", [[2**40], [2**20, 2**20], [2**13] * 8, [0, 2**63], [2**26 + 1]])
def test_huge_declared_shape_without_data_is_too_large_without_allocating(shape):
    m = raw(transition_batch())
    m["obs"] = {"dtype": "<f4", "shape": shape, "data": b""}
    payload = pack(m)
    tracemalloc.start()
    try:
        assert rejection_kind(payload) == "too_large"
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, f"decoding allocated {peak} bytes"


def test_payload_above_the_size_limit_is_too_large_before_parsing(monkeypatch):
    monkeypatch.setattr(codec, "MAX_PAYLOAD_BYTES", 1000)
    payload = codec.encode(messages.Control(header(), command="stop")) + b"\x00" * 1000
    assert rejection_kind(payload, messages.Control) == "too_large"


def test_building_an_invalid_message_fails_like_decoding_it():
    with pytest.raises(WireError) as info:
        messages.Episode(header(), ret=float("nan"), length=1, policy_version=0, env_steps=1)
    assert info.value.kind == "nonfinite"
    with pytest.raises(WireError) as info:
        messages.TransitionBatch(header(), 0, 0, np.zeros((4, 3)), np.zeros((5, 1)), np.zeros(4), np.zeros((4, 3)),
                             np.zeros(4, bool), np.zeros(4, bool), np.zeros(4, np.int64))
    assert info.value.kind == "shape"


def test_reject_counter_counts_per_kind_and_logs_each_kind_once(caplog):
    counter = refusals.RejectCounter(logging.getLogger("test.rejects"))
    good = codec.encode(transition_batch())
    with caplog.at_level(logging.WARNING, logger="test.rejects"):
        for _ in range(3):
            assert counter.decode("spf/run-1/transitions/a", b"\xc1", messages.TransitionBatch, RUN) is None
        assert counter.decode("spf/run-1/transitions/a", good[:10], messages.TransitionBatch, RUN) is None
        assert counter.decode("spf/run-1/transitions/a", good, messages.TransitionBatch, "run-2") is None
        assert counter.decode("spf/run-1/transitions/a", good, messages.TransitionBatch, RUN) is not None
    counts = counter.counts()
    assert counts["malformed"] == 3 and counts["truncated"] == 1 and counts["run"] == 1
    assert set(counts) == set(errors.REJECT_KINDS) and counter.total == 5
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3 and all("spf/run-1/transitions/a" in line for line in lines)
    with caplog.at_level(logging.WARNING, logger="test.rejects"):
        assert counter.decode("spf/run-1/transitions/b", b"\xc1", messages.TransitionBatch, RUN) is None
        assert counter.decode("spf/run-1/transitions/b-$*", good, messages.TransitionBatch, RUN) is None
    assert counter.by_sender() == {"a": 5, "b": 1, "b-$*": 1} and counter.counts()["key"] == 1
    assert len(caplog.records) == 5  # a new sender's first malformed is logged again, and its key refusal


def test_reject_counter_names_at_most_max_senders():
    counter = refusals.RejectCounter(logging.getLogger("test.rejects.many"))
    for i in range(refusals.MAX_REJECT_SENDERS + 100):
        counter.count(WireError("malformed", "x"), f"spf/run-1/transitions/s{i}")
    senders = counter.by_sender()
    assert len(senders) == refusals.MAX_REJECT_SENDERS + 1 and senders["other"] == 100


def test_reject_counter_is_thread_safe():
    counter = refusals.RejectCounter(logging.getLogger("test.rejects.threads"))
    error = WireError("shape", "test")

    def hammer():
        for _ in range(5000):
            counter.count(error, "k")

    threads = [threading.Thread(target=hammer) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert counter.counts()["shape"] == 20000


def possible_kinds(payload: bytes, expected_type: type, run: str | None) -> set[str]:
    """The rejection kinds the documented order of checks allows for ``payload`` (docs/wire.md): framing,
    then the schema version, then the type tag and the exact field set, then run, types, shapes, values."""
    try:
        top = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except ValueError as error:  # msgpack's framing errors (ExtraData, FormatError, ...) are ValueErrors
        return {"truncated"} if "incomplete input" in str(error) or "exceeds max_" in str(error) else {"malformed"}
    except Exception:  # noqa: BLE001 - anything else msgpack refuses is not msgpack
        return {"malformed"}
    if type(top) is not dict or type(top.get("v")) is not int:
        return {"malformed"}
    if top["v"] != messages.SCHEMA_VERSION:
        return {"version"}
    if top.get("type") != expected_type.TYPE or top.keys() != codec.SPECS[expected_type].wire_keys:
        return {"malformed"}
    if run is not None and type(top["run"]) is str and top["run"] != run and keys.ID_PATTERN.match(top["run"]):
        return {"run"}
    return {"malformed", "shape", "nonfinite", "too_large"}


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(), st.text(max_size=8),
                  st.binary(max_size=16))
_value = st.recursive(_leaf, lambda children: st.one_of(
    st.lists(children, max_size=4), st.dictionaries(st.text(max_size=8), children, max_size=4)), max_leaves=12)
_near_miss = st.builds(
    lambda base, changes: pack({**base, **changes}),
    st.sampled_from([raw(m) for m in every_message()]),
    st.dictionaries(st.sampled_from(["v", "type", "run", "seq", "t", "obs", "values", "tensors", "returns",
                                     "granted", "command", "shape", "logp", "ops"]), _value, max_size=3),
)
_payloads = st.one_of(st.binary(max_size=256), _value.map(pack), _near_miss)


@settings(max_examples=400, deadline=None)
@given(payload=_payloads, expected_type=st.sampled_from(list(codec.STREAM_TYPES.values())))
def test_decoding_arbitrary_bytes_raises_only_wire_error(payload, expected_type):
    try:
        codec.decode(payload, expected_type, RUN)
    except WireError as error:
        assert error.kind in possible_kinds(payload, expected_type, RUN), (error, payload[:80])


def test_zero_dim_tensors_keep_their_shape():
    import numpy as np

    msg = messages.Weights(messages.Header("r", "learner", 0, 0.0), version=1, updates=0, env_steps=0, obs_dim=3,
                           act_dim=1, algo="sac", aux="spf", tensors={"scalar": np.ones((), np.float32)})
    assert codec.decode(codec.encode(msg), messages.Weights, "r").tensors["scalar"].shape == ()


_valid = st.sampled_from([codec.encode(m) for m in every_message()])


@settings(max_examples=1000, deadline=None)
@given(payload=_valid, cut=st.floats(0, 1), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), max_size=4),
       expected_type=st.sampled_from(list(codec.STREAM_TYPES.values())))
def test_truncated_or_bit_flipped_messages_raise_only_wire_error(payload, cut, flips, expected_type):
    """Corrupting a valid encoding anywhere never escapes as anything but WireError, and whatever
    still decodes is a valid message (finite, consistent shapes: construction re-checks it)."""
    data = bytearray(payload[: max(1, int(len(payload) * cut))] if cut < 1 else payload)
    for where, mask in flips:
        data[int(where * (len(data) - 1))] ^= mask
    try:
        msg = codec.decode(bytes(data), expected_type, None)
    except WireError as error:
        if not flips and len(data) < len(payload):
            assert error.kind == "truncated", error  # a proper prefix of a valid message, nothing else wrong
        else:
            assert error.kind in possible_kinds(bytes(data), expected_type, None), (error, bytes(data)[:80])
    else:
        assert type(msg) is expected_type


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
