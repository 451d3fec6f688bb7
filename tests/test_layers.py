"""Architecture: spf_core is pure algorithm; importing all of it loads no transport or recording code."""
import pytest
import subprocess
import sys


def test_spf_core_imports_no_zenoh_mcap_or_services():
    code = ("import pkgutil, sys, importlib, spf_core\n"
            "for m in pkgutil.iter_modules(spf_core.__path__): importlib.import_module('spf_core.' + m.name)\n"
            "print(sorted(n for n in sys.modules if n.split('.')[0] in ('zenoh', 'mcap', 'services', 'msgpack')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick
