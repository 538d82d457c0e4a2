"""What every benchmark script shares: options, timing, worker processes and result files.

Timing: a JAX function is compiled first (``jit(f).lower(...).compile()``, the compile time
reported on its own), called once to warm up, then ``repeats`` times, each call ended by
``block_until_ready``; rates are medians. Implementations that are compared are timed
*interleaved* (A, B, A, B, ...) and their ratio is the median of the per-round ratios, so that a
burst of load on a shared machine hits both sides of a round alike.

Worker processes: :func:`run_worker` starts ``python -m benchmarks.<script> --worker SPEC`` in a
fresh interpreter (its own ``XLA_FLAGS`` and x64 setting), optionally pinned to one logical
CPU (it pins itself while parsing its options, before JAX starts its thread pool), and reads
the JSON value the worker prints on its last line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from jaxftc.cli import layout as _layout
from jaxftc.cli import provenance as _provenance

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results"
QUICK_OUT = DEFAULT_OUT / "quick"  # git-ignored: a quick run never overwrites committed results

# XLA:CPU runs each kernel of a loop body as a separate thunk; a loop whose buffers total less
# than ``xla_cpu_small_while_loop_byte_threshold`` (1 kB by default) becomes one kernel. Raising
# the threshold compiles the whole scan into one kernel, without the per-step dispatch.
FUSED_LOOP_FLAG = _layout.SINGLE_KERNEL_LOOPS
# What jaxftc's commands set in their own processes: the fused loop and, on a CPU with AVX-512,
# 512-bit vectors.
COMMANDS_FLAGS = _layout.command_xla_flags()
XLA_MODES = {
    "default": "",
    "fused-loop": FUSED_LOOP_FLAG,
    "one-core": "",
    "commands": COMMANDS_FLAGS,
}
# Once a loop body's buffers exceed 512 bytes, XLA:CPU runs its independent kernels concurrently
# on a thread per core; for a rollout's ~60 small kernels per step the hand-offs cost more than
# they save. `one-core` pins the worker to one CPU, which also makes it the equal-resources
# comparison with single-threaded NumPy.
PINNED_MODES = ("one-core",)


def modes_note(xla_modes: dict[str, str]) -> str:
    """What each XLA mode is, from the flags of a result's ``provenance["xla_modes"]``."""
    return (
        "XLA `default`: no flags; `fused-loop`: "
        f"`XLA_FLAGS={xla_modes['fused-loop']}` (the scan compiled into one kernel); `one-core`: "
        "no flags, the worker process pinned to one logical CPU (`sched_setaffinity`, 1 XLA "
        "device), so XLA runs a step's kernels in sequence on one thread, as NumPy does; "
        f"`commands`: `XLA_FLAGS={xla_modes['commands']}`, what jaxftc's commands set in their "
        "processes (`fused-loop` and, on a CPU with AVX-512, 512-bit vectors)."
    )


def parser(description: str, quick: str, repeats: bool = True) -> argparse.ArgumentParser:
    """The options every script has (``--quick``, ``--out``, ``--json``, ``--repeats``).

    Args:
        description: the script's one-line description.
        quick: what ``--quick`` runs, for its help.
        repeats: whether the script has ``--repeats`` (timed calls of each function).
    """
    p = argparse.ArgumentParser(
        prog=f"python -m benchmarks.{Path(sys.argv[0]).stem}", description=description
    )
    p.add_argument("--quick", action="store_true", help=quick)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="directory of the results (default benchmarks/results; with --quick "
        "benchmarks/results/quick)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the JSON result here")
    if repeats:
        p.add_argument(
            "--repeats", type=int, default=None, help="timed calls (default 5; --quick 3)"
        )
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--pinned", action="store_true", help=argparse.SUPPRESS)
    return p


def parse(p: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse ``argv`` and fill the defaults that depend on ``--quick``; a bad ``--repeats``
    exits 2 naming it. A worker started pinned pins itself here, before JAX starts."""
    args = p.parse_args(argv)
    if args.worker is not None and args.pinned:
        pin_to_one_core()
    if args.out is None:
        args.out = QUICK_OUT if args.quick else DEFAULT_OUT
    if "repeats" in args and args.repeats is None:
        args.repeats = 3 if args.quick else 5
    elif "repeats" in args and args.repeats < 1:
        p.error(f"--repeats = {args.repeats}: must be at least 1")
    return args


def worker_env(mode: str, devices: int, append: dict[str, str] | None = None) -> dict[str, str]:
    """Environment of a worker in XLA mode ``mode`` with ``devices`` XLA CPU devices (1 in a
    pinned mode); ``append``: variables added after the user's own value (``:``-separated)."""
    devices = 1 if mode in PINNED_MODES else devices
    env = {"XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} {XLA_MODES[mode]}"}
    env["XLA_FLAGS"] = env["XLA_FLAGS"].strip()
    for name, value in (append or {}).items():
        env[name] = ":".join(v for v in (os.environ.get(name, ""), value) if v)
    return env


def pin_to_one_core() -> int | None:
    """Restrict this process to the lowest logical CPU it may use, before JAX starts its thread
    pool; returns that CPU, or None where the OS has no ``sched_setaffinity``."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def run_worker(script: str, spec: Any, env: dict[str, str] | None = None, pin: bool = False):
    """Run ``python -m benchmarks.<script> --worker <spec as JSON>`` from the repository root
    with ``env`` added to this process's environment, pinned to one core if ``pin``, and return
    the JSON value it prints on its last stdout line."""
    cmd = [sys.executable, "-m", f"benchmarks.{script}", "--worker", json.dumps(spec)]
    proc = subprocess.run(
        cmd + ["--pinned"] * pin,
        env={**os.environ, **(env or {})},
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"worker {script} {spec} failed with exit code {proc.returncode}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def median(xs: Sequence[float]) -> float:
    """The median of ``xs`` (the mean of the middle two for an even count; NaN if empty)."""
    s = sorted(xs)
    n = len(s)
    if n == 0:
        return float("nan")
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def block(x: Any) -> Any:
    import jax

    return jax.block_until_ready(x)


def compile_jax(fn: Callable, *args, **jit_kwargs):
    """``(compiled, compile_seconds)`` of ``jax.jit(fn, **jit_kwargs)`` at ``args``."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn, **jit_kwargs).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def interleaved(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, list[float]]:
    """Seconds of ``repeats`` calls of each zero-argument callable, round-robin after one
    warm-up call each: ``{name: [seconds, ...]}``."""
    for f in fns.values():
        block(f())
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, f in fns.items():
            t0 = time.perf_counter()
            block(f())
            times[name].append(time.perf_counter() - t0)
    return times


def calibrate(fn: Callable[[int], Any], k0: int, budget: float, k_max: int) -> int:
    """The size ``k`` (``k0 <= k <= k_max``) that makes ``fn(k)`` take about ``budget``
    seconds, from one timed call at ``k0``: slow baselines run shorter streams."""
    t0 = time.perf_counter()
    block(fn(k0))
    per = (time.perf_counter() - t0) / k0
    return int(max(k0, min(k_max, budget / max(per, 1e-12))))


def rates(times: dict[str, list[float]], steps: dict[str, int], against: str):
    """Median rates ``steps / seconds`` of each implementation, and the median over rounds of
    each one's rate over ``against``'s: ``({name: rate}, {name: ratio})``."""
    per_round = {k: [steps[k] / t for t in v] for k, v in times.items()}
    ratio = {
        k: median([a / b for a, b in zip(v, per_round[against], strict=True)])
        for k, v in per_round.items()
        if k != against
    }
    return {k: median(v) for k, v in per_round.items()}, ratio


def loop_body_ops(hlo_text: str) -> dict[str, int]:
    """Kernels per iteration of the while loop with the most of them in a compiled module
    (``compiled.as_text()``): ``fusion`` kernels and buffer ``copy`` ops."""
    import re

    bodies = re.findall(r"while\([^)]*\), condition=[^,]+, body=([%\w.\-]+)", hlo_text)
    best = {"fusion": -1, "copy": -1}
    for name in bodies:
        m = re.search(re.escape(name) + r" \([^\n]*\{\n(.*?)\n\}", hlo_text, re.S)
        if m:
            counts = {k: len(re.findall(rf" {k}\(", m.group(1))) for k in best}
            if counts["fusion"] > best["fusion"]:
                best = counts
    return best


def provenance(dtype: str | None = None) -> dict:
    """Machine, CPU, versions, devices and XLA flags of this process, the load average (how
    shared the machine was) and the time."""
    import jax

    return dict(
        machine=_provenance.machine(),
        versions=_provenance.versions(),
        devices=[str(d) for d in jax.devices()],
        dtype=dtype,
        load_average=os.getloadavg(),
        cpus_allowed=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        time=time.strftime("%Y-%m-%d %H:%M:%S %z"),
    )


def machine_line(prov: dict) -> str:
    """One line: CPU, cores, platform, versions and load average of a :func:`provenance`."""
    m, v = prov["machine"], prov["versions"]
    la = prov.get("load_average")
    load = f", load average {la[0]:.1f}/{la[1]:.1f}/{la[2]:.1f}" if la else ""
    return (
        f"{m['cpu']}, {m['logical_cores']} logical cores, {m['platform']}; "
        f"jax {v.get('jax')}, jaxlib {v.get('jaxlib')}, numpy {v.get('numpy')}, "
        f"control {v.get('control')}, Python {v.get('python')}{load}"
    )


def fmt(x: float | None, digits: int = 3) -> str:
    """A table cell: ``-`` for None/NaN, scientific notation outside [1e-2, 1e6)."""
    if x is None or x != x:
        return "-"
    if x == 0:
        return "0"
    if abs(x) >= 1e6 or abs(x) < 1e-2:
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(headers) + " |", "| " + " | ".join("---" for _ in headers) + " |"]
    for r in rows:
        out.append("| " + " | ".join(fmt(v) if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(out)


def per_mode_line(title: str, per_mode: dict[str, dict[int, float]]) -> str:
    """``- title, mode vs mode: B=..: a vs b, ...`` from ``{mode: {batch: value}}``."""
    modes = list(per_mode)
    return (
        f"- {title}, "
        + " vs ".join(modes)
        + ": "
        + ", ".join(
            f"B={b}: " + " vs ".join(f"{per_mode[m][b]:.0f}" for m in modes)
            for b in per_mode[modes[0]]
        )
    )


MODE_STYLES = {
    "default": "-",
    "fused-loop": "--",
    "one-core": ":",
    "commands": "-.",
    "huge-pages": (0, (1, 1, 4, 1)),
}


def plot_modes(ax, rows, dtype, name, ndev, key="rate_jax", markers="os", colors=("C0", "C2")):
    """The ``{key}_1`` and ``{key}_n`` rates against batch of every XLA mode in ``rows``."""
    for mode, style in MODE_STYLES.items():
        rs = [r for r in rows if r["xla"] == mode and r["dtype"] == dtype]
        if not rs:
            continue
        label = f"{name} 1 dev, {mode}"
        ax.plot(
            [r["batch"] for r in rs],
            [r[f"{key}_1"] for r in rs],
            marker=markers[0],
            linestyle=style,
            c=colors[0],
            label=label,
        )
        sh = [(r["batch"], r[f"{key}_n"]) for r in rs if r[f"{key}_n"]]
        if sh:
            ax.plot(
                *zip(*sh, strict=True),
                marker=markers[1],
                linestyle=style,
                c=colors[1],
                label=f"{name} {ndev} dev, {mode}",
            )


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_outputs(args, stem: str, markdown: str, payload: dict, figure=None) -> None:
    """Write ``stem.md``, ``stem.json`` and ``stem.png`` (if ``figure``) under ``args.out``,
    the JSON also at ``args.json`` if given, and print the markdown."""
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.md", out / f"{stem}.json"]
    _provenance.atomic_write_bytes(paths[0], (markdown.rstrip() + "\n").encode())
    _provenance.write_json(paths[1], payload)
    if args.json is not None:
        _provenance.write_json(args.json, payload)
        paths.append(args.json)
    if figure is not None:
        paths.append(out / f"{stem}.png")
        figure.savefig(paths[-1], dpi=120, bbox_inches="tight")
    for p in paths:
        log(f"wrote {p}")
    print(markdown)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
