"""Regenerate every committed output the documentation cites, with the shipped commands.

Run from the repository root::

    python docs/regenerate.py                  # everything (about an hour on 2 cores)
    python docs/regenerate.py reproduce        # one part (see --list)
    python docs/regenerate.py --root /tmp/d    # write elsewhere than docs/, to compare

Each part runs its commands, each into a fresh folder under ``out/regenerate/``, then copies
only the files the documentation cites into ``ROOT/<target>`` (no trajectories, per-run CSVs,
chunks or job files: the commands write those, the repository does not keep them) and
re-encodes a figure over 200 KB with a 256-colour palette. ``ROOT/regenerated.json``
records, per part, the machine it ran on (CPU model, cores, Python, JAX), the date, the
commands and the time taken.

On the same machine, a rerun gives the same float64 numbers (``reproduce``, ``tune``, the
co-design) up to the last digits; the float32 Monte Carlo and comparison are one realisation of
float32 rounding, which a change of machine or of XLA's compilation changes (the
documentation's pages say by how much).
"""

from __future__ import annotations

import argparse
import datetime
import fnmatch
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
REPOSITORY = ROOT.parent
MAX_FIGURE_BYTES = 200_000

JAXFTC = (sys.executable, "-m", "jaxftc")
WIDE_BOX = ("--bound", "filter.beta=1.2,1200", "--bound", "filter.lam=0.88,880")

# part -> list of (command, target folder under ROOT, {file in the output: name in the target}).
# A pattern keeps every matching file under its own relative path; "*" stays within one folder.
PARTS: dict[str, list[tuple[tuple[str, ...], str, dict[str, str]]]] = {
    "simulate": [((*JAXFTC, "simulate"), "simulate", {"trajectory.png": "", "summary.json": ""})],
    "reproduce": [
        ((*JAXFTC, "reproduce"), "reproduce", {"*.png": "", "metrics.*": ""}),
        (
            (*JAXFTC, "reproduce", "--set", "plant.kind=two_mass"),
            "plants/two_mass",
            {"*.png": "", "metrics.*": ""},
        ),
        (
            (*JAXFTC, "reproduce", "--set", "plant.kind=linear_axis"),
            "plants/linear_axis",
            {"*.png": "", "metrics.*": ""},
        ),
    ],
    "montecarlo": [
        (
            (*JAXFTC, "montecarlo", "--dtype", "float32", "--no-progress"),
            "montecarlo",
            {
                "run.json": "default_run.json",
                "summary.json": "default_summary.json",
                "ecdf_tracking_rmse.png": "ecdf_tracking_rmse.png",
            },
        ),
        (
            (
                *JAXFTC,
                "montecarlo",
                "--config",
                "montecarlo/examples/ageing.toml",
                "--dtype",
                "float32",
                "--no-progress",
            ),
            "montecarlo",
            {
                "run.json": "ageing_run.json",
                "summary.json": "ageing_summary.json",
                "ageing.png": "ageing.png",
            },
        ),
        (
            (
                *JAXFTC,
                "montecarlo",
                "--set",
                "plant.kind=two_mass",
                "--dtype",
                "float32",
                "--no-progress",
            ),
            "montecarlo/two_mass",
            {"*.png": "", "run.json": "", "summary.json": ""},
        ),
        (
            (
                *JAXFTC,
                "montecarlo",
                "--set",
                "plant.kind=linear_axis",
                "--dtype",
                "float32",
                "--no-progress",
            ),
            "montecarlo/linear_axis",
            {"*.png": "", "run.json": "", "summary.json": ""},
        ),
    ],
    "tune": [
        ((*JAXFTC, "tune", "--quiet"), "tune", {"*.png": "", "tuned.*": ""}),
        (
            (*JAXFTC, "tune", "--quiet", "--set", "plant.kind=two_mass", *WIDE_BOX),
            "tune/two_mass",
            {"*.png": "", "tuned.*": ""},
        ),
        (
            (*JAXFTC, "tune", "--quiet", "--set", "plant.kind=linear_axis", *WIDE_BOX),
            "tune/linear_axis",
            {"*.png": "", "tuned.*": ""},
        ),
    ],
    "codesign": [
        (
            (sys.executable, "-m", "tuning.codesign"),
            "tune/codesign",
            {"codesign.*": "", "*/*/*.png": "", "*/*/tuned.*": ""},
        ),
    ],
    "compare": [
        (
            (*JAXFTC, "compare", "--no-progress"),
            "compare",
            {
                "leaderboard.*": "",
                "*.png": "",
                "*/estimates.png": "",
                "run.json": "",
                "compare.toml": "",
                "*/scenario.toml": "",
                "*/default/*.json": "",
                "*/default/config.toml": "",
                "*/tuned/*.json": "",
                "*/tuned/config.toml": "",
                "*/tune/*/tuned.*": "",
            },
        ),
    ],
}


def shown(command) -> str:
    """The command as a user types it."""
    text = " ".join("python" if a == sys.executable else a for a in command)
    return text.replace("python -m jaxftc ", "jaxftc ", 1)


def machine() -> dict:
    """What ran it: the CPU model, its cores, the Python and JAX versions."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib import metadata

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "system": f"{platform.system()} {platform.machine()}",
        "python": platform.python_version(),
        "jax": metadata.version("jax"),
        "jaxftc": metadata.version("jaxftc"),
    }


def shrink(path: Path) -> None:
    """Re-encode a PNG over :data:`MAX_FIGURE_BYTES` with a 256-colour palette (a plot's
    colours survive it; its size falls by about 2-3x)."""
    if path.suffix != ".png" or path.stat().st_size <= MAX_FIGURE_BYTES:
        return
    from PIL import Image

    image = Image.open(path).convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT)
    buffer = io.BytesIO()
    image.save(buffer, "PNG", optimize=True)
    path.write_bytes(buffer.getvalue())


def _matches(relative: str, pattern: str) -> bool:
    parts, wanted = relative.split("/"), pattern.split("/")
    return len(parts) == len(wanted) and all(map(fnmatch.fnmatchcase, parts, wanted))


def keep(out: Path, target: Path, files: dict[str, str]) -> list[str]:
    """Copy the cited files of ``out`` into ``target``; returns their paths under target."""
    kept = []
    for pattern, name in files.items():
        matches = sorted(
            p
            for p in out.rglob("*")
            if p.is_file() and _matches(p.relative_to(out).as_posix(), pattern)
        )
        if not matches:
            raise SystemExit(f"regenerate: {out} has no {pattern}")
        for source in matches:
            relative = name or source.relative_to(out).as_posix()
            destination = target / relative
            destination.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, destination)
            shrink(destination)
            kept.append(relative)
    return kept


def run_part(name: str, root: Path) -> dict:
    record = {"machine": machine(), "date": datetime.date.today().isoformat(), "commands": []}
    for command, target, files in PARTS[name]:
        # A fresh folder under the repository's ignored out/, named relative to the repository
        # (the outputs record the command line as run: it reads the same on every machine).
        relative = Path("out", "regenerate", target)
        out = REPOSITORY / relative
        shutil.rmtree(out, ignore_errors=True)
        argv = [*command, "--out", relative.as_posix()]
        print(f"{name}: {shown(argv[:-1])} DIR -> {root / target}", flush=True)
        start = time.perf_counter()
        try:
            subprocess.run(argv, cwd=REPOSITORY, check=True)
            seconds = time.perf_counter() - start
            kept = keep(out, root / target, files)
        finally:
            shutil.rmtree(out, ignore_errors=True)
        record["commands"].append(
            {
                "command": shown(command),
                "target": target,
                "seconds": round(seconds, 1),
                "files": kept,
            }
        )
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("parts", nargs="*", metavar="PART", help="parts to run (default: all)")
    parser.add_argument("--root", type=Path, default=ROOT, help="where to write (default: docs/)")
    parser.add_argument("--list", action="store_true", help="list the parts and their commands")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown part {', '.join(unknown)} (parts: {', '.join(PARTS)})")
    if args.list:
        for name, commands in PARTS.items():
            for command, target, _ in commands:
                print(f"{name:>10}: {shown(command)} --out DIR -> {target}")
        return 0
    log = args.root / "regenerated.json"
    records = json.loads(log.read_text()) if log.exists() else {}
    for name in args.parts or PARTS:
        records[name] = run_part(name, args.root)
        args.root.mkdir(parents=True, exist_ok=True)
        log.write_text(json.dumps(records, indent=2) + "\n")
    print(f"machine: {json.dumps(machine())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
