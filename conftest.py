"""Repository-root pytest configuration: what the docstring examples (``--doctest-modules``) may use.

``bundle_dir``: a small DEX bundle (tests/bundle_factory: L = 3, M = 4, 48×64, ONNX + OpenVINO), made once per
session and only when a doctest asks for it, so the Session's docstring example runs on a real bundle.
"""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def _doctest_bundle(tmp_path_factory):
    from tests.bundle_factory import make_bundle

    return make_bundle(tmp_path_factory.mktemp("doctest") / "bundle", size=(48, 64), L=3, M=4)


@pytest.fixture(autouse=True)
def _doctest_names(request, doctest_namespace):
    if type(request.node).__name__ == "DoctestItem" and "bundle_dir" in (request.node.dtest.docstring or ""):
        doctest_namespace["bundle_dir"] = request.getfixturevalue("_doctest_bundle")
