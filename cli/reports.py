"""Reading the ``report.json`` that ``nric interpolate`` writes (for ``nric plot`` and the viewer).

Reports are read by key, never by position, and keys may be missing (older reports, other methods): callers
ask for what they need through :func:`require` and get a one-line error naming the file and the key.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .main import UserError

__all__ = ["energy_settings", "read_report", "require"]

REPORT_HINT = "a report.json written by 'nric interpolate'"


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
