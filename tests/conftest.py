"""Before any test module imports torch: OpenMP's idle threads sleep, as in every spf process (spf_core/__init__.py)."""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
