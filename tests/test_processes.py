"""Children started in a session of their own keep the niceness they were given, autogroups included."""
import subprocess
import sys

import pytest

from services.processes import autogroup_nice, child_setup

pytestmark = pytest.mark.quick

READ_OWN = "import os; print(os.getpriority(os.PRIO_PROCESS, 0)); print(open('/proc/self/autogroup').read())"


@pytest.mark.skipif(autogroup_nice() is None, reason="this kernel has no scheduler autogroups")
def test_a_niced_child_in_a_new_session_gives_its_autogroup_the_same_niceness():
    """A new session is a new autogroup, and autogroups share the CPU equally whatever their processes'
    niceness: without the autogroup write a `--nice 19` sweep took half of a 2-core machine."""
    out = subprocess.run([sys.executable, "-c", READ_OWN], capture_output=True, text=True, check=True,
                         start_new_session=True, preexec_fn=child_setup(7)).stdout.splitlines()
    nice = int(out[0])
    assert nice >= 7
    assert out[1].endswith(f"nice {nice}")
