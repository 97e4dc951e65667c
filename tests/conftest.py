import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# `envs/` is a top-level package beside `dhlearn/`; make it importable when run from anywhere
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

os.environ.setdefault("MPLBACKEND", "Agg")
if "PYTEST_XDIST_WORKER" in os.environ:
    # one pytest-xdist worker per core (scripts/setup.sh test): torch's own thread pool of one
    # thread a core in every worker would oversubscribe the machine (read when torch is imported)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def shipped_exports(tmp_path_factory):
    """``get(run_name) -> onnx_path``: a shipped run (``runs/<run_name>``) exported once for the
    whole session, into a temporary folder, and shared by every test file that needs it (an
    export of an lm_ik run costs two batched LM solves and a trace: seconds on a loaded host).

    Tests must treat the folder as read-only (copy it to tamper with it). The export's own
    ONNX-vs-torch check runs on ``check_states`` states (policy_helpers.EXPORT_CHECK_STATES by
    default; the shipped CLI's 1000 is untouched); every test compares the graph again on states
    of its own. Every user of one run must ask for the same number.
    """
    # lazy: torch and the exporter only for the tests that ask for an export
    from dhlearn.policy.export import export_policy
    from policy_helpers import EXPORT_CHECK_STATES

    cache: dict = {}

    def get(run_name: str, check_states: int = EXPORT_CHECK_STATES):
        if run_name not in cache:
            run = ROOT / "runs" / run_name
            assert (run / "model.zip").exists(), f"no shipped run at {run}"  # shipped: its absence is a failure
            cache[run_name] = (check_states, export_policy(run, tmp_path_factory.mktemp(run_name), check_states=check_states)[0])
        got, onnx_path = cache[run_name]
        assert got == check_states, f"{run_name} was exported for this session with check_states={got}, not {check_states}"
        return onnx_path
    return get
