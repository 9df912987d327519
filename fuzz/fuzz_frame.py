"""Coverage-guided fuzzing of the SKEL/1 parser with atheris (libFuzzer for Python).

Every input is a candidate raw message. The property: ``frame.parse`` either raises FrameError
or returns a Frame that ``frame.serialize`` writes as text ``parse`` reads back to the same
frame (seq, bodies, their ids and states; coordinates to 0.1 mm), so nothing the parser lets
through can make the daemon publish a frame its own clients cannot parse.

    .venv/bin/python fuzz/fuzz_frame.py fuzz/corpus/frame -runs=100000
    .venv/bin/python fuzz/fuzz_frame.py NEW_DIR fuzz/corpus/frame -max_total_time=600

libFuzzer writes new interesting inputs into the first corpus directory: give it a scratch one
first when the kept corpus should not grow (tests/test_fuzz.py does). The kept corpus is small
seed frames, one per file (``fuzz/corpus/frame``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import atheris
import numpy  # noqa: F401 - loaded first, so only edge's own modules are instrumented

sys.path.insert(0, str(Path(__file__).resolve().parent))

with atheris.instrument_imports():
    from check import check  # the property; edge.frame is instrumented through it

    from edge.core import frame  # noqa: F401 - instrumented for coverage


def test_one_input(data: bytes) -> None:
    check(data)


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
