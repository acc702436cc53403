"""Start-up cost of the command line: import time and wall time of ``starship-mj`` commands.

For each command it prints the time Python spent importing modules (``python -X importtime``: the
sum of the top-level imports' cumulative times), which engines were loaded (NumPy, SciPy, CasADi,
MuJoCo, matplotlib, Dask, tqdm), and the median wall time of the whole command over ``--repeats``
runs. ``--source DIR`` also runs another checkout's package (e.g. an exported older commit) with
this interpreter, for a before/after comparison in one run.

    python bench/cli_startup.py [--repeats 5] [--source DIR ...]

Run it on a quiet machine; under load, compare only figures printed by one run.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Packages whose import is the start-up cost worth knowing about.
ENGINES = ("numpy", "scipy", "casadi", "mujoco", "matplotlib", "dask", "distributed", "tqdm")
# "import time: <self us> | <cumulative us> | <indent><module>"
IMPORT_LINE = re.compile(r"^import time:\s+\d+ \|\s+(\d+) \|( *)(\S+)$")


def commands(folder: Path) -> list[tuple[str, list[str]]]:
    """The measured command lines; the last two do real work in ``folder``."""
    return [
        ("--help", ["--help"]),
        ("solve --help", ["solve", "--help"]),
        ("replay --help", ["replay", "--help"]),
        ("verify --help", ["verify", "--help"]),
        ("montecarlo --help", ["montecarlo", "--help"]),
        ("solve (no plots)", ["solve", "--out", str(folder), "--no-plots"]),
        (
            "replay open-loop (no plots)",
            ["replay", str(folder), "--mode", "open-loop", "--no-plots"],
        ),
    ]


def run_once(
    argv: list[str], env: dict[str, str], importtime: bool, cwd: Path
) -> tuple[float, str]:
    """Wall time (s) of one command run in ``cwd`` (not a checkout: ``-m`` would import from it)
    and its stderr; a failing command stops the bench."""
    flags = ["-X", "importtime"] if importtime else []
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, *flags, "-m", "starship_mj", *argv],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        check=False,
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"starship-mj {' '.join(argv)} failed ({proc.returncode}): {proc.stderr}")
    return wall, proc.stderr


def import_profile(stderr: str) -> tuple[float, list[str]]:
    """Total import time (s) and the engines imported, from ``-X importtime`` output."""
    total_us, loaded = 0, set()
    for line in stderr.splitlines():
        m = IMPORT_LINE.match(line)
        if m is None:
            continue
        cumulative, indent, name = int(m.group(1)), m.group(2), m.group(3)
        if indent == " ":  # a top-level import (nested ones are inside its cumulative time)
            total_us += cumulative
        root = name.split(".")[0]
        if root in ENGINES:
            loaded.add(root)
    return total_us * 1e-6, sorted(loaded)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="wall-time runs per command")
    parser.add_argument(
        "--source",
        type=Path,
        action="append",
        default=[],
        help="also run this checkout's package (PYTHONPATH); repeatable. The runs of every "
        "source alternate, so load on the machine falls on all of them alike",
    )
    args = parser.parse_args()
    sources: list[Path | None] = [None, *args.source]
    envs = [{**os.environ, "OMP_NUM_THREADS": "1"} for _ in sources]
    for env, source in zip(envs, sources, strict=True):
        if source is not None:
            env["PYTHONPATH"] = str(source.resolve())
    names = ["installed" if s is None else str(s) for s in sources]
    print(f"load average {os.getloadavg()[0]:.2f}; sources: {', '.join(names)}")
    print(f"{'command':<30} {'source':<24} {'imports s':>9} {'wall s':>7}  engines loaded")
    with tempfile.TemporaryDirectory() as tmp:
        folders = [Path(tmp) / f"sol{i}" for i in range(len(sources))]
        work = [Path(tmp) / f"cwd{i}" for i in range(len(sources))]
        for w in work:
            w.mkdir()
        for label, _ in commands(folders[0]):
            walls: list[list[float]] = [[] for _ in sources]
            profiles = []
            for k in range(len(sources)):
                argv = dict(commands(folders[k]))[label]
                profiles.append(import_profile(run_once(argv, envs[k], True, work[k])[1]))
            for _ in range(args.repeats):
                for k in range(len(sources)):
                    argv = dict(commands(folders[k]))[label]
                    walls[k].append(run_once(argv, envs[k], False, work[k])[0])
            for k, name in enumerate(names):
                imports_s, loaded = profiles[k]
                shown = ", ".join(loaded) or "none"
                wall = statistics.median(walls[k])
                print(f"{label:<30} {name[-24:]:<24} {imports_s:9.3f} {wall:7.3f}  {shown}")


if __name__ == "__main__":
    main()
