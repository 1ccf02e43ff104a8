"""What the application records of the machine: the processor's identity beside its model
name, since machines reporting one name differ in speed and in floating-point results."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from drift_experiments.provenance import cpu_identity, provenance

CPUINFO = Path("/proc/cpuinfo")


@pytest.mark.skipif(
    not CPUINFO.is_file() or "flags" not in CPUINFO.read_text(), reason="needs x86 Linux"
)
def test_the_cpu_identity_is_read_from_cpuinfo():
    text = CPUINFO.read_text()
    identity = cpu_identity()
    assert identity["family"] == int(re.search(r"^cpu family\s*:\s*(\d+)", text, re.M)[1])
    assert identity["model"] == int(re.search(r"^model\s*:\s*(\d+)", text, re.M)[1])
    flags = set(re.search(r"^flags\s*:(.*)$", text, re.M)[1].split())
    widest = [v for v in ("avx512f", "avx2", "avx", "sse4_2") if v in flags]
    assert identity["vector"] == (widest[0] if widest else "none")
    assert provenance()["cpu_id"] == identity
