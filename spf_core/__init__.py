"""spf_core: the SPF algorithms (encoders, auxiliary tasks, SAC, PPO, replay), with no transport.

Importing it before torch makes idle OpenMP threads sleep instead of spin (``OMP_WAIT_POLICY=PASSIVE``,
unless the environment sets it; torch's OpenMP reads it once, when torch loads). A learner's torch
threads share the machine with actors and other processes, and spinning threads that wait for a
descheduled peer made 2-thread updates 30x slower here (README, "Learner precision, compilation and
threads"). The `spf` command sets it first thing too, and the tests in their conftest.
"""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
