"""``nric plot``: step energies and solver convergence of interpolation reports (matplotlib, off screen)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from conftest import assert_one_line_error, import_cli

from nric import shapes
from nric.io import save_mesh

pytest.importorskip("matplotlib", reason="nric plot needs matplotlib (pip install nric[plot])")

import_cli()
from nric_cli import main as cli  # noqa: E402
from nric_cli import plot  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    return code, capsys.readouterr().err


def _one_line_error(code, err, *fragments):
    assert_one_line_error(code, err, "nric", *fragments)


@pytest.fixture(scope="module")
def run_folders(tmp_path_factory):
    """Two real runs of ``nric interpolate`` on a small sheet: the geodesic and the linear blend."""
    root = tmp_path_factory.mktemp("runs")
    V, F = shapes.grid(4, 3)
    a, b = root / "a.ply", root / "b.ply"
    save_mesh(a, shapes.roll(V, 0.05), F)
    save_mesh(b, shapes.twist(shapes.roll(V, 0.3), 0.5, axis=0), F)
    for method in ("geodesic", "linear"):
        code = cli.main(["-q", "interpolate", str(a), str(b), "--steps", "4", "--method", method,
                         "--out", str(root / method), "--no-progress"])
        assert code == 0
    return root / "geodesic", root / "linear"


def _ydata(ax):
    return {line.get_label(): np.asarray(line.get_ydata(), float) for line in ax.get_lines()}


def test_plot_of_one_report_draws_its_numbers(run_folders, tmp_path, capsys):
    report_path = run_folders[0] / "report.json"
    report = json.loads(report_path.read_text())
    fig = plot.figure([report_path])
    steps, energy, residuals = fig.axes  # one column of three panels
    lines = _ydata(steps)
    assert np.array_equal(lines["total"], report["step_energies"])
    assert np.array_equal(lines["membrane"], report["step_energies_membrane"])
    assert np.array_equal(lines["bending"], report["step_energies_bending"])
    f = [h["f"] for h in report["history"]]
    assert len(f) >= 2 and np.array_equal(next(iter(_ydata(energy).values())), f)
    residual_lines = _ydata(residuals)
    assert np.array_equal(residual_lines["max |G| (violation)"], [h["violation"] for h in report["history"]])
    assert residuals.get_yscale() == "log"
    assert "geodesic / kkt, K = 4" in steps.get_title()

    out = tmp_path / "figs" / "P.png"
    code, err = _run(capsys, "plot", report_path, "-o", out)
    assert code == 0 and "wrote" in err
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 20_000
    assert [p.name for p in out.parent.iterdir()] == ["P.png"]  # atomic: no temporary left behind


def test_two_reports_side_by_side_share_each_rows_range(run_folders, tmp_path, capsys):
    paths = [folder / "report.json" for folder in run_folders]
    fig = plot.figure(paths)
    axes = np.array(fig.axes).reshape(3, 2)
    assert axes[0, 0].get_ylim() == axes[0, 1].get_ylim()  # step energies compare across the columns
    assert "linear" in axes[0, 1].get_title() and "geodesic" in axes[0, 0].get_title()
    texts = [t.get_text() for t in axes[1, 1].texts]
    assert texts == ["no solver iterations (method linear)"]
    code, _ = _run(capsys, "plot", *paths, "-o", tmp_path / "both.svg")
    assert code == 0 and (tmp_path / "both.svg").read_text().lstrip().startswith("<?xml")


def test_older_reports_without_history_or_split_are_drawn_with_a_note(tmp_path, capsys):
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"method": "geodesic", "n_steps": 3, "step_energies": [1.0, 2.0, 1.5],
                                "path_energy": 13.5, "success": False}))
    fig = plot.figure([path])
    steps, energy, _ = fig.axes
    assert set(_ydata(steps)) == {"total"}
    assert any("split not in this report" in t.get_text() for t in steps.texts)
    assert [t.get_text() for t in energy.texts] == ["no solver history in this report (older version)"]
    assert "NOT converged" in steps.get_title()
    code, _ = _run(capsys, "plot", path, "-o", tmp_path / "old.png")
    assert code == 0


def test_plot_errors(tmp_path, capsys, run_folders):
    good = run_folders[0] / "report.json"
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    no_steps = tmp_path / "no_steps.json"
    no_steps.write_text(json.dumps({"method": "geodesic"}))
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"step_energies": [1, 2], "step_energies_membrane": [1]}))
    a_list = tmp_path / "list.json"
    a_list.write_text("[1, 2]")
    out = tmp_path / "p.png"
    cases = [
        ([bad_json], ["bad.json", "expected a report.json written by 'nric interpolate'", "invalid JSON"]),
        ([no_steps], ["no_steps.json", "has no 'step_energies'"]),
        ([wrong], ["'step_energies_membrane' has 1 entries, expected 2"]),
        ([a_list], ["a JSON object", "got a JSON list"]),
        ([tmp_path / "missing.json"], ["missing.json", "No such file"]),
        ([run_folders[0]], ["got a folder", "report.json"]),
        ([good, good, good], ["expected one or two reports, got 3"]),
    ]
    for reports, fragments in cases:
        _one_line_error(*_run(capsys, "plot", *reports, "-o", out), *fragments)
    _one_line_error(*_run(capsys, "plot", good, "-o", tmp_path / "p.jpg"), "-o: expected a file name ending in .png")
    disguised = tmp_path / "report.png"  # a report under an image's name: never written over
    disguised.write_text(good.read_text())
    _one_line_error(*_run(capsys, "plot", disguised, "-o", disguised), "refusing to overwrite")
    assert json.loads(disguised.read_text())["method"] == "geodesic"
    _one_line_error(*_run(capsys, "plot", good, "-o", out, "--dpi", "5"), "--dpi: expected 20 to 1200, got 5")
    assert not out.exists() and json.loads(good.read_text())["method"] == "geodesic"


def test_missing_matplotlib_names_the_extra(monkeypatch, capsys, tmp_path):
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"pip install nric\[plot\]"):
        plot.import_matplotlib()
    report = tmp_path / "r.json"
    report.write_text(json.dumps({"step_energies": [1.0]}))
    _one_line_error(*_run(capsys, "plot", report, "-o", tmp_path / "p.png"), "needs matplotlib", "nric[plot]")
