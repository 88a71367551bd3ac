"""Every benchmark module imports: `make bench` is too long for CI, so a name moved elsewhere in the code
would otherwise break it unnoticed (as a constant moved out of daemon/loop.py once nearly did)."""
import importlib
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.mark.parametrize("module", sorted(p.stem for p in BENCH.glob("*.py")))
def test_the_benchmark_module_imports(module):
    importlib.import_module(f"bench.{module}")
