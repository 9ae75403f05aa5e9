"""pytest-benchmark setup for ``bench/bench_*.py`` (never collected by the plain test run: the
project's ``testpaths`` is ``tests/`` and these files do not match ``test_*.py``).

Run: ``.venv/bin/python -m pytest bench/ --benchmark-only --bundle DIR`` (or set
``UGOTME_BENCH_BUNDLE=DIR``); without a bundle every benchmark is skipped.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

BUNDLE_ENV = "UGOTME_BENCH_BUNDLE"
THREADS_ENV = "UGOTME_BENCH_THREADS"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--bundle", action="store", default=os.environ.get(BUNDLE_ENV),
                     help=f"bundle folder to benchmark (default ${BUNDLE_ENV})")
    parser.addoption("--bench-threads", action="store", type=int,
                     default=int(os.environ.get(THREADS_ENV, "2")),
                     help="intra-op threads of the sessions and of torch (default 2)")


def pytest_collect_file(parent: pytest.Collector, file_path: Path):
    if file_path.suffix == ".py" and file_path.name.startswith("bench_"):
        return pytest.Module.from_parent(parent, path=file_path)
    return None


@pytest.fixture(scope="session")
def bundle_dir(request: pytest.FixtureRequest) -> Path:
    value = request.config.getoption("--bundle")
    if not value:
        pytest.skip(f"no bundle: pass --bundle DIR or set ${BUNDLE_ENV}")
    path = Path(value)
    if not (path / "manifest.json").is_file():
        pytest.fail(f"{path} is not a bundle folder (no manifest.json)")
    return path


@pytest.fixture(scope="session")
def bench_threads(request: pytest.FixtureRequest) -> int:
    return int(request.config.getoption("--bench-threads"))


@pytest.fixture(scope="session")
def dialogue_text():
    from ugotme.bench.dialogue import load_dialogues

    return load_dialogues()


@pytest.fixture(scope="session")
def stages(bundle_dir: Path, bench_threads: int):
    from ugotme.bench.cli import bundle_label
    from ugotme.bench.stages import OrtStages, StageOptions
    from ugotme.runtime.bundle.manifest import Manifest

    return OrtStages(bundle_dir, bundle_label(Manifest.load(bundle_dir)), StageOptions(threads=bench_threads))


@pytest.fixture(scope="session")
def stage_inputs(stages, dialogue_text):
    from ugotme.bench.stages import StageInputs

    inputs = StageInputs.build(dialogue_text, frame_count=10)
    inputs.faces = stages.face_batch(inputs, 8)
    return inputs
