"""The exit status of every `spf` command: one meaning per number (listed in the README)."""
from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    OK = 0
    FAILED = 1               # spf up: a service failed; reproduce: the weights differ; offline tools: bad data
    BAD_CONFIG = 2           # a bad flag, config file or environment variable (the field is named); up: a used run id
    BUS_UNREACHABLE = 3      # the Zenoh session could not be opened (endpoint, credentials); up: a busy --listen port
    NO_CREDIT = 4            # actor: no learner granted credit within actor.first_credit_timeout_s
    RECORDING_UNWRITABLE = 5  # recorder: the MCAP file cannot be created or written (path, disk full)
    UNREADABLE_INPUT = 6     # inspect / reproduce: the recording cannot be read or lacks what is needed
    INTERRUPTED = 130        # up, replay, sweep stopped by Ctrl-C
