"""What every dex-edge command line shares: exit codes, strict JSON, early output checks, Ctrl-C and SIGTERM.

Every CLI (``dex-export``, ``dex-profile``, ``dex-calib``, ``dex-camera``, ``dex-train``, ``dex-run``) runs its
work through :func:`run_cli`, so they all behave the same way:

* exit codes :data:`EXIT_CODES_HELP` (also printed at the end of each ``--help``);
* ``--json`` prints one strict JSON object (RFC 8259: no ``NaN`` / ``Infinity``; non-finite numbers become
  ``null``) on success *and* on failure (``{"ok": false, "error": ..., "exit_code": ...}``);
* SIGTERM is handled like Ctrl-C (temp files are removed, nothing is half-written; exit 130);
* output paths are checked for writability before any long work starts (:func:`check_writable_file`).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import tempfile
import traceback
from pathlib import Path
from typing import Any, Callable, Iterator

from dex_edge.calib.errors import DexError

EXIT_OK = 0
EXIT_FAILED = 1       # the work ran and did not succeed (a parity gate, a frame that could not be processed)
EXIT_USAGE = 2        # bad input: an argument, a file, a bundle; the message names it
EXIT_INTERNAL = 3     # a bug: the traceback is printed, please report it
EXIT_INTERRUPTED = 130

EXIT_CODES_HELP = ("exit codes: 0 ok; 1 the work ran but failed (e.g. a parity gate; see the message); 2 bad "
                   "input (the message names the argument, file or field); 3 internal error (a bug: the traceback "
                   "is printed); 130 interrupted by Ctrl-C or SIGTERM (nothing half-written is left behind)")


class CliParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors honour ``--json`` (one strict JSON failure object on stdout) and exit
    with :data:`EXIT_USAGE`, like every other bad input. Sub-parsers inherit it."""

    _json_requested = False

    def parse_args(self, args: Any = None, namespace: Any = None) -> Any:  # type: ignore[override]
        argv = list(sys.argv[1:] if args is None else args)
        CliParser._json_requested = any(a == "--json" or a.startswith("--json=") for a in argv)
        return super().parse_args(argv, namespace)

    def error(self, message: str) -> Any:  # type: ignore[override]
        if CliParser._json_requested:
            print(dumps({"ok": False, "error": f"{self.prog}: {message}", "exit_code": EXIT_USAGE}))
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def int_at_least(lo: int, what: str | None = None) -> Callable[[str], int]:
    """An argparse ``type`` for integers >= ``lo``; the message says "a positive integer" for lo = 1, else
    "an integer >= lo" (or ``what``)."""
    want = what or ("a positive integer" if lo == 1 else f"an integer >= {lo}")

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want}, got {s!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected {want}, got {v}")
        return v
    return parse


def json_safe(obj: Any) -> Any:
    """``obj`` with numpy scalars/arrays turned into Python values and non-finite floats into None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy arrays and scalars
        return json_safe(obj.tolist())
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return str(obj)


def dumps(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text (``allow_nan=False`` after :func:`json_safe`)."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False)


def check_writable_file(path: str | os.PathLike, arg: str, missing_folders_ok: bool = False) -> Path:
    """Refuse an output file path that cannot be written, before any work: its folder must exist and accept a new
    file, and the path must not be a directory. With ``missing_folders_ok`` the folder may be missing if the
    nearest existing one above it is a folder that accepts new entries (the writer creates the rest; nothing is
    created here). Raises DexError naming ``arg``."""
    p = Path(path)
    if p.is_dir():
        raise DexError(f"{arg} {p}: is a directory; expected a file path")
    parent = p.parent if str(p.parent) else Path(".")
    if missing_folders_ok:
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if parent.exists() and not parent.is_dir():
            raise DexError(f"{arg} {p}: {parent} is a file, not a folder")
    if not parent.is_dir():
        raise DexError(f"{arg} {p}: folder {parent} does not exist")
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=f".{p.name}.probe-", delete=True):
            pass
    except OSError as e:
        raise DexError(f"{arg} {p}: cannot write there ({e.strerror or type(e).__name__}: {parent})") from None
    if p.exists() and not os.access(p, os.W_OK):
        raise DexError(f"{arg} {p}: exists and is not writable")
    return p


def check_writable_dir(path: str | os.PathLike, arg: str) -> Path:
    """Refuse an output folder that cannot be created or written, before any work. Raises DexError naming ``arg``."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise DexError(f"{arg} {p}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".probe-", delete=True):
            pass
    except OSError as e:
        raise DexError(f"{arg} {p}: cannot write there ({e.strerror or type(e).__name__})") from None
    return p


_INTERRUPT_REQUESTED: list[int] = []


def check_interrupted() -> None:
    """Raise KeyboardInterrupt if a SIGTERM arrived whose KeyboardInterrupt was swallowed.

    Python runs a signal handler at the next bytecode of the main thread, which can be inside a finalizer
    (``__del__``, a weakref callback, GC) where exceptions are printed and dropped; long operations call this at
    their stage boundaries so such a signal still stops the work."""
    if _INTERRUPT_REQUESTED:
        raise KeyboardInterrupt(f"signal {_INTERRUPT_REQUESTED[0]}")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt, so ``finally`` clean-ups run as on Ctrl-C (and is
    remembered for :func:`check_interrupted`)."""
    def handler(signum: int, frame: Any) -> None:
        _INTERRUPT_REQUESTED.append(signum)
        raise KeyboardInterrupt(f"signal {signum}")

    _INTERRUPT_REQUESTED.clear()
    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_cli(work: Callable[[], int], prog: str, json_mode: bool = False,
            failure: Callable[[BaseException], dict] | None = None) -> int:
    """Run a CLI's ``work()`` (returns its exit code) with the shared error handling; see the module docstring.

    ``failure(exc)`` may add fields to the ``--json`` failure object (e.g. dex-export's report)."""
    def fail(exc: BaseException, code: int, text: str) -> int:
        print(text, file=sys.stderr)
        if json_mode:
            doc = {"ok": False, "error": str(exc) if str(exc) else type(exc).__name__, "exit_code": code}
            if failure is not None:
                with contextlib.suppress(Exception):
                    doc.update(failure(exc))
            print(dumps(doc))
        return code

    with sigterm_as_interrupt():
        try:
            return work()
        except DexError as e:
            return fail(e, getattr(e, "exit_code", EXIT_USAGE), f"error: {e}")
        except KeyboardInterrupt as e:
            return fail(e, EXIT_INTERRUPTED, f"{prog}: interrupted; nothing half-written was left behind")
        except Exception as e:  # a bug or a tool failure, not a user mistake: keep the traceback for the report
            traceback.print_exc()
            return fail(e, EXIT_INTERNAL, f"{prog}: internal error: {type(e).__name__}: {e} (please report this)")
