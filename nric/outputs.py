"""Results on disk as nric's commands write them: a folder of frames and ``report.json``.

A result folder is made in a temporary folder beside its destination (``.<name>.XXXX.tmp``) and renamed into
place at the end, so neither a reader nor a killed process ever sees half a result: the destination holds all of
it or none. ``nric interpolate`` / ``extrapolate`` and every job of ``nric batch`` write through the functions
here, so a batch job's folder is exactly what the command would have written.

- :func:`interpolate_to_folder`, :func:`extrapolate_to_folder`, :func:`mean_to_folder`: solve and write.
- :func:`write_frames_folder`: frames + report, atomically.
- :func:`replace_folder`, :func:`install_folder`: the final rename (replacing an old folder, or keeping an
  equivalent one that another attempt already put there).
"""

from __future__ import annotations

import json
import shutil
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["FolderRun", "extrapolate_to_folder", "install_folder", "interpolate_to_folder", "mean_to_folder",
           "replace_folder", "temp_folder", "write_frames_folder"]


@dataclass
class FolderRun:
    """What a ``*_to_folder`` call computed and wrote.

    Attributes
    ----------
    result : InterpolationResult, ExtrapolationResult or MeanResult
    report : dict
        The report as written (``report.json``).
    resampled : ResampledPath or None
        With ``frames=N`` (interpolation only).
    warnings : list of warnings.WarningMessage
        The library warnings recorded during the solve (the caller decides how to show them).
    written : bool
        False where ``keep`` kept a folder that was already there (the result was dropped, not written).
    """

    result: object
    report: dict
    resampled: object = None
    warnings: list = field(default_factory=list)
    written: bool = True


def replace_folder(new: Path, out: Path) -> None:
    """Rename the finished folder ``new`` to ``out``, replacing an old ``out`` without a moment where neither exists.

    The old folder is moved aside first and deleted only once the new one is in place, so a crash in between leaves
    the old results (under ``.<name>.old-*``) rather than nothing; a failed rename puts the old one back.
    """
    if not out.exists():
        new.rename(out)
        return
    aside = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    aside.rmdir()  # mkdtemp made a unique name; rename needs it free
    out.rename(aside)
    try:
        new.rename(out)
    except BaseException:
        aside.rename(out)
        raise
    shutil.rmtree(aside, ignore_errors=True)


def install_folder(new: Path, out: Path, keep=None) -> bool:
    """Put the finished folder ``new`` in place as ``out``; returns whether it was installed.

    ``keep(out) -> bool``: where ``out`` exists (or appears while renaming: another attempt of the same job
    finished first) and ``keep`` says it is equivalent, ``new`` is deleted and ``out`` left untouched, so two
    attempts of one job leave one result. Otherwise an old ``out`` is replaced (:func:`replace_folder`).
    """
    new, out = Path(new), Path(out)
    if keep is not None and out.exists() and keep(out):
        shutil.rmtree(new, ignore_errors=True)
        return False
    try:
        replace_folder(new, out)
    except OSError:
        if keep is not None and out.exists() and keep(out):  # lost a race against an equivalent attempt
            shutil.rmtree(new, ignore_errors=True)
            return False
        raise
    return True


def temp_folder(out: Path) -> Path:
    """A new empty temporary folder beside ``out`` (``.<name>.XXXX.tmp``), for a result renamed into place."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))


def write_frames_folder(out, frames, faces, report: dict, *, inputs=(), fmt: str = "ply", write_report: bool = True,
                        names=None, keep=None) -> bool:
    """Write ``frames`` (each ``(n_vertices, 3)``) as ``out/frame_NNN.<fmt>`` plus ``out/report.json``, atomically.

    Names are zero-padded to at least three digits (``names`` overrides them); ``report["frames"]`` is set to them.
    ``write_report=False`` leaves the report out of the folder (the caller writes it elsewhere). ``keep``: see
    :func:`install_folder`. Returns whether the folder was installed.
    """
    from .io import save_mesh

    out = Path(out)
    if names is None:
        digits = max(3, len(str(len(frames) - 1)))
        names = [f"frame_{k:0{digits}d}.{fmt}" for k in range(len(frames))]
    report["frames"] = list(names)
    tmp = temp_folder(out)
    try:
        for name, V in zip(names, frames):
            save_mesh(tmp / name, V, faces, inputs=inputs)
        if write_report:
            (tmp / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        return install_folder(tmp, out, keep)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def interpolate_to_folder(out, A, B, F, n_steps: int, *, inputs, options=None, start=None, skip: bool = True,
                          progress=None, frames: int | None = None, resample: str | None = None,
                          resample_error: bool = False, fmt: str = "ply", write_report: bool = True,
                          report_extra: dict | None = None, space=None, keep=None) -> FolderRun:
    """What ``nric interpolate`` computes and writes: the geodesic A -> B, written as a folder of frames.

    Parameters
    ----------
    out : path
        The result folder (``frame_000.<fmt>`` ... and ``report.json``), replaced atomically.
    A, B : (n_vertices, 3) float arrays
    F : (n_faces, 3) int array
    n_steps : int
    inputs : sequence of paths
        The input files: listed in the report as ``inputs``, and never overwritten.
    options : dict
        Keyword arguments of :func:`nric.interpolate` (``method``, ``solver``, ``bending_weight``, ...).
    start : str or sequence of arrays, optional
        Overrides ``options["start"]`` (the frames of an earlier run).
    skip, progress : see :func:`nric.interpolate`.
    frames, resample, resample_error : optional
        Resample the path to ``frames`` frames (:meth:`nric.ShapeSpace.resample`).
    report_extra : dict, optional
        Keys added to the report.
    space : ShapeSpace, optional
        Solve on this space (its ``mu``, ``lam`` must be the options'); default a new one, as :func:`nric.interpolate`.
    keep : callable(Path) -> bool, optional
        See :func:`install_folder`.
    """
    options = dict(options or {})
    if start is not None:
        options["start"] = start
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if space is None:
            from .geodesic import interpolate

            result = interpolate(A, B, F, n_steps, **options, progress=progress, skip=skip)
        else:
            result = space.interpolate(A, B, n_steps, **options, progress=progress, skip=skip)
        report = result.report()
        report["inputs"] = [str(p) for p in inputs]
        vertices, resampled = result.vertices, None
        if frames is not None:
            from .space import ShapeSpace

            resampler = space if space is not None else ShapeSpace(F, mu=options.get("mu", 1.0),
                                                                  lam=options.get("lam", 1.0))
            resampled = resampler.resample(result, frames, mode=resample or "exact", error=resample_error)
            vertices = resampled.vertices
            report["resample"] = resampled.report()
    report.update(report_extra or {})
    written = write_frames_folder(out, vertices, result.faces, report, inputs=inputs, fmt=fmt,
                                  write_report=write_report, keep=keep)
    return FolderRun(result, report, resampled, list(caught), written)


def extrapolate_to_folder(out, A, A1, F, n_steps: int, *, inputs, options=None, progress=None, fmt: str = "ply",
                          write_report: bool = True, report_extra: dict | None = None, space=None,
                          keep=None) -> FolderRun:
    """What ``nric extrapolate`` computes and writes: the geodesic shot from A through A1, ``n_steps`` steps,
    as a folder of frames (``options``: those of :meth:`nric.ShapeSpace.extrapolate`; the rest as
    :func:`interpolate_to_folder`)."""
    from .space import ShapeSpace

    space = ShapeSpace(F) if space is None else space
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = space.extrapolate(A, A1, n_steps, progress=progress, **(options or {}))
    report = result.report()
    report["inputs"] = [str(p) for p in inputs]
    report.update(report_extra or {})
    digits = max(3, len(str(n_steps)))
    names = [f"frame_{k:0{digits}d}.{fmt}" for k in range(len(result.vertices))]
    written = write_frames_folder(out, result.vertices, result.faces, report, inputs=inputs, names=names,
                                  write_report=write_report, keep=keep)
    return FolderRun(result, report, None, list(caught), written)


def mean_to_folder(out, meshes, F, *, inputs, weights=None, options=None, progress=None, fmt: str = "ply",
                   report_extra: dict | None = None, space=None, keep=None) -> FolderRun:
    """The elastic mean of ``meshes`` (as ``nric mean`` computes it) written as a folder: ``out/mean.<fmt>`` and
    ``out/report.json`` (the report of ``nric mean``, ``output`` naming the mesh file)."""
    from .io import save_mesh
    from .space import ShapeSpace

    space = ShapeSpace(F) if space is None else space
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = space.mean(meshes, weights, progress=progress, **(options or {}))
    out = Path(out)
    name = f"mean.{fmt}"
    report = result.report()
    report["inputs"] = [str(p) for p in inputs]
    report["output"] = name
    report.update(report_extra or {})
    tmp = temp_folder(out)
    try:
        save_mesh(tmp / name, result.vertices, result.faces, inputs=inputs)
        (tmp / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        written = install_folder(tmp, out, keep)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FolderRun(result, report, None, list(caught), written)
