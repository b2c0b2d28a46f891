"""``nric plot REPORT.json [REPORT2.json] -o OUT.png``: the numbers of an interpolation as one figure.

Reads the ``report.json`` of ``nric interpolate`` (:mod:`nric_cli.reports`) and draws, per report:

1. the step energies along the path, ``W[z_{k-1}, z_k]`` for ``k = 1 .. K``: total, membrane and bending
   (a geodesic spreads the energy evenly over the steps);
2. the solver's path energy per iteration (``history``);
3. its constraint violation ``max |G|`` and optimality per iteration (log scale).

Two reports are drawn side by side, in columns sharing each row's axis range so they compare. Reports
without ``history`` or the split step energies (older versions) are drawn with what they have and say so.
matplotlib (the ``plot`` extra) is imported by the handler only; the figure is rendered off screen (Agg) and
written atomically (``.png``, ``.pdf`` or ``.svg``, from the suffix).
"""

from __future__ import annotations

import io
import logging
import math
from pathlib import Path

from .main import UserError, add_command

__all__ = ["add_parsers", "figure", "handle_plot", "import_matplotlib"]

log = logging.getLogger("nric.cli")

EXTRA_HINT = "pip install nric[plot]"
FORMATS = (".png", ".pdf", ".svg")
COLORS = {"total": "#222222", "membrane": "#1f77b4", "bending": "#d62728", "violation": "#9467bd",
          "optimality": "#2ca02c"}


def import_matplotlib():
    """``(Figure, FigureCanvasAgg)``, or an ImportError that says how to install matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError(f"nric plot needs matplotlib, which is not installed ({exc}); {EXTRA_HINT}") from exc
    return Figure, FigureCanvasAgg


def add_parsers(subparsers) -> None:
    parser = add_command(subparsers, "plot", handle_plot,
                         help="plot step energies and solver convergence of interpolation reports (matplotlib)",
                         description="Plot the step energies along the path (total, membrane, bending) and the "
                                     "solver's convergence (path energy, max |G| and optimality per iteration) "
                                     "of one report.json of 'nric interpolate', or of two side by side.")
    parser.add_argument("reports", metavar="REPORT", type=Path, nargs="+",
                        help="report.json of 'nric interpolate' (one, or two side by side)")
    parser.add_argument("-o", "--out", dest="out", type=Path, required=True,
                        help="output image (.png, .pdf or .svg)")
    parser.add_argument("--dpi", type=int, default=120, help="resolution of a .png (default %(default)s)")


# --------------------------------------------------------------------------- reading
def _floats(report: dict, key: str, path) -> list | None:
    """``report[key]`` as a list of floats, None if missing; a UserError if present but not numbers."""
    values = report.get(key)
    if values is None:
        return None
    if not isinstance(values, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                               for v in values):
        raise UserError(f"{path}: '{key}' must be a list of numbers, got {str(values)[:60]}")
    return [float(v) for v in values]


def _series(path) -> dict:
    """What the figure draws from one report (missing optional parts are None)."""
    from .reports import read_report, require

    report = read_report(path)
    steps = _floats(report, "step_energies", path)
    if steps is None:
        require(report, "step_energies", path, "the step energies plot")
    membrane = _floats(report, "step_energies_membrane", path)
    bending = _floats(report, "step_energies_bending", path)
    for key, values in (("step_energies_membrane", membrane), ("step_energies_bending", bending)):
        if values is not None and len(values) != len(steps):
            raise UserError(f"{path}: '{key}' has {len(values)} entries, expected {len(steps)} "
                            f"(one per step, as 'step_energies')")
    history = report.get("history")
    if history is not None and not (isinstance(history, list) and all(isinstance(h, dict) for h in history)):
        raise UserError(f"{path}: 'history' must be a list of objects, got {str(history)[:60]}")
    columns = {}
    for key in ("iteration", "f", "violation", "optimality"):
        values = [h.get(key) for h in history or []]
        columns[key] = [float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan
                        for v in values]
    name = path.parent.name if path.name == "report.json" and path.parent.name else path.stem
    return {"path": path, "name": name, "method": report.get("method"), "solver": report.get("solver"),
            "path_energy": report.get("path_energy"), "success": report.get("success"),
            "steps": steps, "membrane": membrane, "bending": bending,
            "history": None if history is None else columns}


def _title(s: dict) -> str:
    method = s["method"] or "?"
    if s["solver"]:
        method = f"{method} / {s['solver']}"
    parts = [f"{s['name']}: {method}, K = {len(s['steps'])}"]
    if isinstance(s["path_energy"], (int, float)):
        parts.append(f"path energy {s['path_energy']:.6g}")
    if s["success"] is False:
        parts.append("NOT converged")
    return ", ".join(parts)


# --------------------------------------------------------------------------- drawing
def figure(paths):
    """The matplotlib ``Figure`` of one or two reports (see the module docstring)."""
    Figure, _ = import_matplotlib()
    series = [_series(Path(p)) for p in paths]
    n = len(series)
    fig = Figure(figsize=(6.4 * n, 8.4), layout="constrained")
    axes = fig.subplots(3, n, squeeze=False, sharey="row")
    for col, s in enumerate(series):
        _draw_steps(axes[0, col], s)
        _draw_history(axes[1, col], axes[2, col], s)
        axes[0, col].set_title(_title(s), fontsize=10)
    # One scale per row (the columns share it): log for step energies that are positive and spread over more
    # than a factor 30 (membrane and bending often differ by orders), log for max |G| and optimality where any
    # is positive (matplotlib leaves out the zeros there).
    energies = [v for s in series for key in ("steps", "membrane", "bending") for v in s[key] or []
                if math.isfinite(v)]
    if energies and min(energies) > 0 and max(energies) > 30 * min(energies):
        axes[0, 0].set_yscale("log")
    residuals = [v for s in series if s["history"] for key in ("violation", "optimality")
                 for v in s["history"][key] if math.isfinite(v)]
    if any(v > 0 for v in residuals):
        axes[2, 0].set_yscale("log")
    for row in axes:  # shared ranges: re-enable tick labels hidden by sharey, so each column reads alone
        for ax in row:
            ax.tick_params(which="both", labelleft=True)
    return fig


def _draw_steps(ax, s: dict) -> None:
    k = list(range(1, len(s["steps"]) + 1))
    ax.plot(k, s["steps"], "o-", color=COLORS["total"], label="total")
    for key in ("membrane", "bending"):
        if s[key] is not None:
            ax.plot(k, s[key], "s--" if key == "membrane" else "^--", color=COLORS[key], label=key, ms=4)
    if s["membrane"] is None or s["bending"] is None:
        ax.text(0.02, 0.04, "membrane / bending split not in this report (older version)", transform=ax.transAxes,
                fontsize=8, color="#666666")
    ax.set_xlabel("step k  (shape k-1 to shape k)")
    ax.set_ylabel(r"step energy $W[z_{k-1}, z_k]$")
    ax.margins(y=0.25)
    ax.set_xticks(k if len(k) <= 16 else k[:: max(len(k) // 8, 1)])
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, ncol=3, loc="upper center")


def _draw_history(ax_f, ax_g, s: dict) -> None:
    from matplotlib.ticker import MaxNLocator

    history = s["history"]
    message = None
    if history is None:
        message = "no solver history in this report (older version)"
    elif not history["iteration"]:
        message = f"no solver iterations (method {s['method'] or '?'})"
    for ax, ylabel in ((ax_f, "path energy (objective)"), (ax_g, "max |G| and optimality")):
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if message:
            ax.text(0.5, 0.5, message, transform=ax.transAxes, ha="center", va="center", fontsize=9,
                    color="#666666")
            ax.set_xticks([])
    if message:
        return
    it = history["iteration"]
    ax_f.plot(it, history["f"], "o-", color=COLORS["total"], ms=4)
    for ax in (ax_f, ax_g):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_g.plot(it, history["violation"], "o-", color=COLORS["violation"], label="max |G| (violation)", ms=4)
    ax_g.plot(it, history["optimality"], "s-", color=COLORS["optimality"], label="optimality", ms=4)
    ax_g.legend(fontsize=8)


# --------------------------------------------------------------------------- command
def handle_plot(args) -> int:
    if len(args.reports) > 2:
        raise UserError(f"REPORT: expected one or two reports, got {len(args.reports)}")
    suffix = args.out.suffix.lower()
    if suffix not in FORMATS:
        raise UserError(f"-o: expected a file name ending in {', '.join(FORMATS)}, got {str(args.out)!r}")
    if not 20 <= args.dpi <= 1200:
        raise UserError(f"--dpi: expected 20 to 1200, got {args.dpi}")
    try:
        _, FigureCanvasAgg = import_matplotlib()
    except ImportError as exc:
        raise UserError(str(exc)) from exc
    from nric.io import atomic_write, check_output_path

    args.out.parent.mkdir(parents=True, exist_ok=True)
    check_output_path(args.out, inputs=args.reports)
    fig = figure(args.reports)
    buffer = io.BytesIO()
    FigureCanvasAgg(fig).print_figure(buffer, format=suffix[1:], dpi=args.dpi)
    with atomic_write(args.out, "wb", inputs=args.reports) as handle:
        handle.write(buffer.getvalue())
    log.info("wrote %s", args.out)
    return 0
