"""facemorph's pytest plugin: fixtures for suites that test face experiments, and a metrics report.

Installed with facemorph (the ``pytest11`` entry point ``facemorph``), so a user's suite gets it by
installing the package. Fixtures:

``canonical_face``
    The 468-vertex canonical face: ``.vertices`` (468, 3) float64 cm, ``.faces`` (m, 3) int64,
    ``.regions`` (facemorph.canonical.CanonicalFace).
``synthetic_performance``
    A factory: ``synthetic_performance(seed=0, shapes=4, noise_mm=0.5, frames=300)`` gives a
    :class:`facemorph.synthetic.SyntheticPerformance`: noisy ``frames`` (T, 468, 3) cm, the ``clean``
    truth, the true ``weights`` (T, k) and the true rig (``.rig()``, a BlendshapeModel). ``shapes``:
    how many of the synthetic expression fields, or their names.
``demo_session``
    The demo's capture (facemorph.demo's synthetic clip through the full pipeline), made once per
    test session in a temporary folder; a :class:`facemorph.session.Session` with its metric
    landmarks kept.
``ict_rig``
    ICT-FaceKit's head with its 53 expressions (a BlendshapeModel, cm), from the folder in
    ``--ict-facekit PATH`` or ``$FACEMORPH_ICT_FACEKIT``; the test is skipped, with the reason, when
    neither points at one.
``facemorph_record``
    ``facemorph_record(name, value)``: put a measured number in this test's report.

``--facemorph-report FILE`` writes, for every test, its outcome and the numbers it measured
(everything :mod:`facemorph.testing` asserted on, and what ``facemorph_record`` was given) as JSON.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

ICT_ENV = "FACEMORPH_ICT_FACEKIT"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("facemorph")
    group.addoption("--facemorph-report", metavar="FILE", default=None,
                    help="write each test's measured facemorph metrics (and outcome) to FILE as JSON")
    group.addoption("--ict-facekit", metavar="PATH", default=None,
                    help=f"ICT-FaceKit's model folder for the ict_rig fixture (or ${ICT_ENV})")


class _Report:
    """The measurements of every test, by node id."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.tests: dict[str, dict[str, Any]] = {}

    def entry(self, nodeid: str) -> dict[str, Any]:
        return self.tests.setdefault(nodeid, {"outcome": None, "metrics": {}})

    def add(self, nodeid: str, name: str, value: Any) -> None:
        plain = isinstance(value, int | float | str | bool | None)
        self.entry(nodeid)["metrics"][name] = value if plain else str(value)

    def write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps({"tests": self.tests}, indent=1, sort_keys=True, default=float))


_REPORT_KEY = pytest.StashKey[_Report]()


def pytest_configure(config: pytest.Config) -> None:
    path = config.getoption("--facemorph-report")
    if path:
        config.stash[_REPORT_KEY] = _Report(Path(path))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    """While a test runs, what facemorph.testing measures goes to its report entry."""
    from . import testing

    report = item.config.stash.get(_REPORT_KEY, None)
    if report is None:
        return (yield)
    testing.set_recorder(lambda name, value: report.add(item.nodeid, name, value))
    try:
        return (yield)
    finally:
        testing.set_recorder(None)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    rep = yield
    report = item.config.stash.get(_REPORT_KEY, None)
    if report is not None and (rep.when == "call" or rep.outcome != "passed"):
        report.entry(item.nodeid)["outcome"] = rep.outcome
    return rep


def pytest_sessionfinish(session: pytest.Session) -> None:
    report = session.config.stash.get(_REPORT_KEY, None)
    if report is not None:
        report.write()


@pytest.fixture
def facemorph_record(request: pytest.FixtureRequest):
    """``facemorph_record(name, value)``: a number for this test's report (``--facemorph-report``)."""
    report = request.config.stash.get(_REPORT_KEY, None)

    def record(name: str, value: Any) -> None:
        if report is not None:
            report.add(request.node.nodeid, name, value)

    return record


@pytest.fixture(scope="session")
def canonical_face():
    """The 468-vertex canonical face (vertices cm, faces, regions)."""
    from .canonical import load_canonical_face

    return load_canonical_face()


@pytest.fixture
def synthetic_performance():
    """A factory of synthetic performances with known truth (see the module doc)."""
    from .synthetic import FIELD_NAMES
    from .synthetic import synthetic_performance as make

    def factory(seed: int = 0, shapes: int | list[str] | tuple[str, ...] = 4, noise_mm: float = 0.5,
                frames: int = 300):
        if isinstance(shapes, int):
            if not 1 <= shapes <= len(FIELD_NAMES):
                raise ValueError(f"shapes: expected 1 to {len(FIELD_NAMES)} fields or their names, got {shapes}")
            names = tuple(FIELD_NAMES[:shapes])
        else:
            names = tuple(shapes)
        return make(frames=frames, noise_mm=noise_mm, seed=seed, names=names)

    return factory


@pytest.fixture(scope="session")
def demo_session(tmp_path_factory: pytest.TempPathFactory):
    """The demo clip captured once per test session (metric landmarks kept)."""
    from .capture import CaptureSettings, capture
    from .demo import make_demo_clip, write_clip

    folder = tmp_path_factory.mktemp("facemorph_demo")
    clip = write_clip(folder / "clip.mp4", make_demo_clip())
    return capture(clip, folder / "session.npz", CaptureSettings(keep_landmarks=True))


@pytest.fixture(scope="session")
def ict_rig(request: pytest.FixtureRequest):
    """ICT-FaceKit's rig (BlendshapeModel, cm); skipped with the reason when it is not given."""
    given = request.config.getoption("--ict-facekit") or os.environ.get(ICT_ENV)
    if not given:
        pytest.skip(f"ict_rig needs ICT-FaceKit's model folder: pass --ict-facekit PATH or set ${ICT_ENV}")
    folder = Path(given)
    if not folder.is_dir():
        pytest.skip(f"ict_rig: {folder} is not a folder (ICT-FaceKit's FaceXModel, with expressions/)")
    from .retarget.rigs import load_rig

    return load_rig(folder, units="cm")
