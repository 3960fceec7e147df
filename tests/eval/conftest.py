"""Eval's fixtures (``gen_dataset``, ``b4_run``) live in tests/conftest.py, shared with the CLI
tests; the dataset's sizes, for the eval tests."""

from tests.conftest import GEN_N_TEST as N_TEST  # noqa: F401
from tests.conftest import GEN_N_TRAJ as N_TRAJ  # noqa: F401
