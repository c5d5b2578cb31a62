"""Process plumbing (transport.process) that every role shares."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FREED_THEN_RELEASED = """
import json, re
from transport import release_free_heap

def rss_mb():
    return int(re.search(r"VmRSS:\\s+(\\d+)", open("/proc/self/status").read()).group(1)) / 1024

# 60 MB in 2 kB blocks (beyond pymalloc's 512 bytes: glibc's heap), every other one freed, then
# the rest but one at the top: glibc keeps the freed pages mapped until something trims them
blocks = [bytes(2048) for _ in range(30_000)]
del blocks[::2]
top = blocks[-1]
del blocks[:-1]
before = rss_mb()
released = release_free_heap()
print(json.dumps({"released": released, "before": before, "after": rss_mb()}))
"""


def test_the_heap_freed_at_start_up_goes_back_to_the_os():
    r = subprocess.run([sys.executable, "-c", FREED_THEN_RELEASED], cwd=ROOT, capture_output=True, text=True,
                       timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["released"], "this machine's C library has no malloc_trim (glibc does)"
    assert out["after"] < out["before"] - 30, out  # most of the 60 MB, held behind the last block
