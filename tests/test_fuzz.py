"""Seeded fuzzing of every input depfusion reads (``tests/fuzz_inputs.py``): 600 damaged scenes,
pair files, disparity maps, images, COLMAP text and binary models and Middlebury par files, each
run through ``validate``, ``ingest`` or ``import`` in a child process limited to 2 GB of address
space. Each must end in exit 0, or exit 2 with messages naming the case's files and nothing
written; never a traceback or a Python warning. The seed is fixed (``$DEPFUSION_FUZZ_SEED``
picks another), so a run is repeatable."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MEMORY_LIMIT = 2 << 30
SEED = int(os.environ.get("DEPFUSION_FUZZ_SEED", "2008"))
CASES = 600


def test_damaged_inputs_end_in_exit_0_or_a_message(tmp_path):
    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))

    proc = subprocess.run(
        [sys.executable, "-m", "tests.fuzz_inputs", str(tmp_path), "--seed", str(SEED), "--cases", str(CASES)],
        capture_output=True, text=True, cwd=REPO, preexec_fn=limit, timeout=600,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    failures = report["failures"]
    assert not failures, "\n\n".join(
        f"case {f['case']} ({f['kind']}: {f['file']}, {f['mutation']}): {f['why']}" for f in failures[:5])
    assert report["cases"] == CASES and len(report["kinds"]) == 7
    codes = report["exit_codes"]
    for kind in report["kinds"]:  # the mutations reach both outcomes for every kind of input
        assert codes.get(f"{kind} 2", 0) >= 0.3 * report["kinds"][kind], (kind, codes)
    assert sum(n for k, n in codes.items() if k.endswith(" 0")) >= 0.05 * CASES
