"""The optional parts stay optional: neither ``import nric`` (every module of it) nor ``nric --help`` (every
command's help) imports polyscope or matplotlib; the help does not import numpy either."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from conftest import REPO

_PROBE = textwrap.dedent("""
    import importlib, importlib.util, json, pkgutil, sys
    sys.path.insert(0, {repo!r})
    try:
        import nric_cli
    except ImportError:  # not installed: this checkout's cli/ under its installed name
        spec = importlib.util.spec_from_file_location("nric_cli", {init!r}, submodule_search_locations=[{cli!r}])
        sys.modules["nric_cli"] = module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    from nric_cli.main import main
    seen = {{}}
    optional = ("polyscope", "matplotlib", "numpy")
    for argv in (["--help"], ["view", "--help"], ["plot", "--help"], ["interpolate", "--help"]):
        try:
            main(argv)
        except SystemExit:
            pass
        seen[" ".join(argv)] = sorted(m for m in optional if m in sys.modules)
    import nric
    for info in pkgutil.walk_packages(nric.__path__, "nric."):
        importlib.import_module(info.name)
    seen["import nric (all modules)"] = sorted(m for m in optional[:2] if m in sys.modules)
    print("RESULT " + json.dumps(seen))
""")


def test_neither_nric_nor_the_help_imports_the_viewer_or_plotting():
    script = _PROBE.format(repo=str(REPO), init=str(REPO / "cli" / "__init__.py"), cli=str(REPO / "cli"))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=REPO)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout + proc.stderr
    seen = json.loads(lines[-1][len("RESULT "):])
    assert seen == {"--help": [], "view --help": [], "plot --help": [], "interpolate --help": [],
                    "import nric (all modules)": []}, seen
