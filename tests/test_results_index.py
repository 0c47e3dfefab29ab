"""`benchmarks/results/README.md` lists every results file with its script (kept true by a check)."""

import sys

from helpers import ROOT, run


def test_the_results_index_is_current():
    proc = run([sys.executable, ROOT / "benchmarks" / "results_index.py", "--check"], check=False)
    assert proc.returncode == 0, proc.stderr + proc.stdout
