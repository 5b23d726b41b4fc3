"""Shared test fixtures. ``../shared`` sits beside the checkout (locally and in CI)."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """Path under ../shared, failing with a clear message if the folder is missing."""
    if not SHARED.is_dir():
        pytest.fail(f"../shared not found at {SHARED}: the test data lives beside the checkout "
                    "(clone the project so that shared/ is a sibling of the repository)", pytrace=False)
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.fail(f"{p} is missing from ../shared", pytrace=False)
    return p


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return shared_path()


@pytest.fixture
def one_torch_thread():
    """Run the test with one torch thread (restored after): on a shared 2-core machine two OpenMP threads run
    ~10x slower than one under contention. Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
