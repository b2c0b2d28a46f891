"""Reading what ``nric interpolate`` writes: its ``report.json`` (for ``nric plot`` and the viewer) and its frames.

Reports are read by key, never by position, and keys may be missing (older reports, other methods): callers
ask for what they need through :func:`require` and get a one-line error naming the file and the key.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path

from .main import UserError

__all__ = ["FRAME_NAME", "energy_settings", "frame_paths", "read_report", "require"]

REPORT_HINT = "a report.json written by 'nric interpolate'"
# The formats nric interpolate writes (--format ply|obj) and OFF; not STL, whose reader merges corners by
# position (correspondence is not guaranteed), and nothing else that may lie beside the frames (pictures).
FRAME_SUFFIXES = ("ply", "obj", "off")
FRAME_NAME = re.compile(rf"frame_(\d+)\.({'|'.join(FRAME_SUFFIXES)})")


def frame_paths(folder) -> list:
    """``folder/frame_NNN.ply`` (or ``.obj``, ``.off``) sorted by frame number.

    Raises
    ------
    FileNotFoundError
        No such folder, or no frame files in it.
    UserError
        Two files of one frame number (``frame_003.ply`` and ``frame_003.obj``).
    """
    import errno

    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(errno.ENOENT, "frames folder not found", str(folder))
    numbered = sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := FRAME_NAME.fullmatch(p.name)))
    if not numbered:
        raise FileNotFoundError(errno.ENOENT, "no frame_NNN.ply (.obj, .off) files in this folder", str(folder))
    for (k, p), (k_next, q) in itertools.pairwise(numbered):
        if k == k_next:
            raise UserError(f"{folder}: frame {k} is there twice ({p.name} and {q.name}); "
                            f"keep one format per folder")
    return [p for _, p in numbered]


def read_report(path) -> dict:
    """The report at ``path`` as a dict.

    Raises
    ------
    FileNotFoundError
        No such file (reported by the CLI in one line).
    UserError
        Not JSON, or not a JSON object.
    """
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: expected {REPORT_HINT}, got a folder (did you mean {path / 'report.json'}?)")
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        report = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: expected {REPORT_HINT}, got invalid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(report, dict):
        raise UserError(f"{path}: expected {REPORT_HINT} (a JSON object), got a JSON {type(report).__name__}")
    return report


def require(report: dict, key: str, path, what: str):
    """``report[key]``, or a UserError naming the file, the key and what it is needed for."""
    if report.get(key) is None:
        raise UserError(f"{path}: the report has no '{key}', needed for {what} (written by 'nric interpolate' "
                        f"of this version; older reports lack it: run the interpolation again)")
    return report[key]


def energy_settings(report: dict | None) -> dict:
    """``{'bending_weight', 'mu', 'lam'}`` found in a report's ``settings`` (finite numbers only)."""
    settings = (report or {}).get("settings") or {}
    if not isinstance(settings, dict):
        return {}
    out = {}
    for ours, theirs in (("bending_weight", "bending_weight"), ("mu", "mu"), ("lam", "lambda")):
        value = settings.get(theirs)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            out[ours] = float(value)
    return out
