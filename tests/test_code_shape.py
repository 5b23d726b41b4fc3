"""The shape rules of the package code (issue 14): files hold one idea, functions do one thing.

* No package file over 500 lines unless its module docstring says why (a line starting ``Why this file is long:``).
* No function or method over 80 lines.
* No statement after a ``return`` / ``raise`` in the same block (unreachable code).
Tests and benchmarks are exempt. The limits are the project's written rules; the test only makes them visible.
"""
from __future__ import annotations

import ast

from tests.conftest import REPO

PARTS = ("calib", "runtime", "export", "train", "synth")
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80
LONG_FILE_REASON = "Why this file is long:"


def _package_files():
    for part in PARTS:
        d = REPO / part
        if d.is_dir():
            yield from sorted(d.rglob("*.py"))


def test_files_hold_one_idea():
    long = []
    for f in _package_files():
        text = f.read_text(encoding="utf-8")
        n = text.count("\n") + 1
        doc = ast.get_docstring(ast.parse(text)) or ""
        if n > MAX_FILE_LINES and LONG_FILE_REASON not in doc:
            long.append(f"{f.relative_to(REPO)}: {n} lines")
    assert not long, (f"package files over {MAX_FILE_LINES} lines without '{LONG_FILE_REASON} ...' in their "
                      "docstring:\n" + "\n".join(long))


def test_functions_are_short():
    long = []
    for f in _package_files():
        tree = ast.parse(f.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{f.relative_to(REPO)}:{node.lineno} {node.name}: {n} lines")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long)


def test_no_unreachable_statements():
    dead = []
    for f in _package_files():
        tree = ast.parse(f.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            for field in ("body", "orelse", "finalbody"):
                block = getattr(node, field, None)
                if not isinstance(block, list):
                    continue
                for i, stmt in enumerate(block[:-1]):
                    if isinstance(stmt, (ast.Return, ast.Raise, ast.Continue, ast.Break)):
                        dead.append(f"{f.relative_to(REPO)}:{block[i + 1].lineno}")
    assert not dead, "statements after return/raise/continue/break:\n" + "\n".join(dead)
