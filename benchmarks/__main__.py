"""``python -m benchmarks [--quick] [--out DIR] [--only time-error,scaling,skipping]``

Runs the benchmark suite and writes, into ``DIR`` (default ``benchmarks/results``): one CSV per study
(``time_error.csv``, ``scaling.csv``, ``scaling_exponents.csv``, ``skip_region.csv``, ``skip_rules.csv``), PNG
plots (``time_error.png``, ``scaling.png``, ``skip_region.png``) and ``summary.md`` with the tables. ``--quick``
uses small scenes (under a minute on a 2-core machine); the full mode adds the shared meshes and generated
surfaces up to 20k vertices (tens of minutes). One thread unless ``NRIC_NUM_THREADS`` says otherwise.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

from .common import markdown_table, print_table, set_threads, write_csv

STUDIES = ("time-error", "scaling", "skipping")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small scenes, under a minute")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    parser.add_argument("--only", default=",".join(STUDIES), help=f"comma-separated subset of {STUDIES}")
    args = parser.parse_args(argv)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(only) - set(STUDIES))
    if unknown:
        parser.error(f"--only: unknown studies {unknown}, expected a subset of {STUDIES}")
    set_threads(1)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mode = "quick" if args.quick else "full"
    summary = [f"# nric benchmarks ({mode} mode)", "",
               f"Machine: {platform.machine()}, Python {platform.python_version()}, one thread.", ""]

    if "time-error" in only:
        from . import time_error

        rows = time_error.run(args.quick)
        write_csv(out / "time_error.csv", rows)
        time_error.plot(rows, out / "time_error.png")
        cols = ["scene", "K", "method", "setting", "wall_s", "iterations", "energy_excess", "vertex_deviation",
                "max_G"]
        print_table("time against error", rows, cols)
        summary += ["## Time against error", "", "![time against error](time_error.png)", "",
                    markdown_table(rows, cols), ""]

    if "scaling" in only:
        from . import scaling

        rows = scaling.run(args.quick)
        fits = scaling.exponents(rows)
        write_csv(out / "scaling.csv", rows)
        write_csv(out / "scaling_exponents.csv", fits)
        scaling.plot(rows, out / "scaling.png")
        cols = ["study", "scene", "n_vertices", "K", "wall_s", "iterations", "factorizations", "peak_rss_GB",
                "success"]
        print_table("scaling", rows, cols)
        print_table("fitted exponents", fits, list(fits[0]) if fits else [])
        summary += ["## Scaling", "", "![scaling](scaling.png)", "", markdown_table(rows, cols), "",
                    markdown_table(fits, list(fits[0])) if fits else "", ""]

    if "skipping" in only:
        from . import skipping

        region, rules = skipping.run(args.quick)
        write_csv(out / "skip_region.csv", region)
        write_csv(out / "skip_rules.csv", rules)
        skipping.plot(region, out / "skip_region.png")
        cols = ["scene", "n_vertices", "variant", "wall_s", "speedup", "free_edges", "energy_excess",
                "vertex_deviation", "success"]
        print_table("region of change", region, cols)
        rule_cols = ["rule", "with_rule_s", "without_s", "saving", "note"]
        print_table("what is skipped", rules, rule_cols)
        summary += ["## What is skipped", "", "![region of change](skip_region.png)", "",
                    markdown_table(region, cols), "", markdown_table(rules, rule_cols), ""]

    summary.append(f"Total benchmark time: {time.perf_counter() - t0:.0f} s.")
    (out / "summary.md").write_text("\n".join(summary) + "\n")
    print(f"\nwrote {out}/summary.md and the CSV and PNG files ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
