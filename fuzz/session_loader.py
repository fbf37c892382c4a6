"""Coverage-guided fuzzing of the session loader with atheris (optional; not part of the test suite).

Any byte string written as a session file must load or raise one ``ValueError``; anything else
(a crash, another exception type, a hang) is a finding. The hypothesis tests in
``tests/test_fuzz_loaders.py`` cover the same contract with fixed examples on every CI run.

Run: ``pip install -e '.[fuzz]' && python fuzz/session_loader.py -atheris_runs=200000 -max_len=200000 CORPUS/``
with ``CORPUS/`` seeded by one small real session (any ``facemorph capture`` output); findings are
written to the working folder as ``crash-*`` files, as with any libFuzzer target.
"""

from __future__ import annotations

import os
import sys
import tempfile

import atheris

with atheris.instrument_imports():
    from facemorph.session import Session

PATH = os.path.join(tempfile.mkdtemp(prefix="facemorph-fuzz-"), "session.npz")


def test_one_input(data: bytes) -> None:
    with open(PATH, "wb") as fh:
        fh.write(data)
    try:
        Session.load(PATH)
    except ValueError:
        pass  # the contract: bad input is one clean ValueError


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
