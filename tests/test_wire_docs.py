"""docs/wire.md's decoding snippet, run as written (plain zenoh + msgpack + numpy), decodes a live stream."""
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from services.protocol import bus, codec, keys, messages
from tests.topology import Topology, wait_until

DOC = Path(__file__).resolve().parents[1] / "docs" / "wire.md"


def test_documented_plain_decoder_reads_transitions_from_the_bus(tmp_path):
    snippet = re.search(r"## Decoding with zenoh and msgpack only\s+```python\n(.*?)```", DOC.read_text(),
                        re.S).group(1)
    assert "services" not in snippet and "spf_core" not in snippet  # someone else's script: no project imports
    topo = Topology(tmp_path, "docs-run", {})
    topo.start_router()
    script = snippet.replace("tcp/127.0.0.1:7447", topo.endpoint).replace("my-run", "docs-run")
    script = script.replace("time.sleep(60)", "time.sleep(6)")
    reader = subprocess.Popen([sys.executable, "-u", "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    session = topo.session()
    try:
        pub = bus.data_publisher(session, keys.transitions_key("docs-run", "7"))
        assert wait_until(lambda: bus.wait_for_subscriber(pub, 0.5), 20), "the documented subscriber never matched"
        stamp = messages.Stamper("docs-run", "7")
        obs = np.ones((64, 17), np.float32)
        for i in range(3):
            pub.put(codec.encode(messages.TransitionBatch(stamp(), policy_version=0, first_step=64 * i, obs=obs,
                                                     act=np.zeros((64, 6)), rew=np.zeros(64), next_obs=obs,
                                                     terminated=np.zeros(64, bool), truncated=np.zeros(64, bool),
                                                     episode=np.zeros(64, np.int64))))
            time.sleep(0.1)
        out, _ = reader.communicate(timeout=30)
    finally:
        session.close()
        topo.stop()
    lines = [line for line in out.splitlines() if line.startswith("spf/docs-run/transitions/7")]
    assert lines == [f"spf/docs-run/transitions/7 7 {seq} (64, 17)" for seq in range(3)], out
