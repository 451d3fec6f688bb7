"""What an spf recording holds besides the messages: metadata names, channel naming, chunking (docs/wire.md)."""

CONFIG_METADATA = "spf.config"        # the run config: one entry per top-level key, its value as JSON text
RECORDING_METADATA = "spf.recording"  # run id, schema version, key expression, start time
MSGPACK = "msgpack"                   # message encoding of the wire channels (one per Zenoh key)
JSON_SUFFIX = "/json"                 # <key>/json: the JSON twin of a metrics, episode or eval channel
DEFAULT_CHUNK_SIZE = 256 * 1024       # small zstd chunks: a killed recorder loses at most the one in progress
MCAP_MAGIC = b"\x89MCAP0\r\n"
