"""The installed package (not the source tree) has every module and its data files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def source_modules() -> list[str]:
    names = []
    for package in ("starship_mj", "optimize", "mjcf"):
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            if parts[-1] != "__main__":
                names.append(".".join(parts))
    return names


def test_every_module_and_data_file_is_importable_outside_the_source_tree(tmp_path: Path):
    code = (
        "import importlib, sys\n"
        f"for name in {source_modules()!r}:\n"
        "    importlib.import_module(name)\n"
        "import mjcf, starship_mj\n"
        "from starship_mj.aero import default_table_path, load_aero_model\n"
        "assert mjcf.scene_path().is_file() and mjcf.vehicle_path().is_file()\n"
        "assert default_table_path().is_file()\n"
        "load_aero_model()\n"
        "from starship_mj.viewer.server import static_files\n"
        "assert {'index.html', 'app.js', 'style.css'} <= set(static_files())\n"
        "print(starship_mj.__file__)\n"
    )
    # cwd elsewhere: only the installed distribution can satisfy the imports.
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr


def test_help_lists_every_subcommand():
    proc = subprocess.run([sys.executable, "-m", "starship_mj", "--help"], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0
    for command in ("solve", "verify", "replay", "render", "montecarlo", "run", "serve"):
        assert command in proc.stdout
    assert "not built yet" not in proc.stdout
