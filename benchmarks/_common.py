"""Shared helpers of the benchmark scripts: device setup, timing, ratios, goals and outputs.

Timing rules (every script): JAX functions are compiled first with ``jit(f).lower(...).compile()``
and the compile time is reported on its own; then one warm-up call; then ``repeats`` timed calls,
each ended by ``block_until_ready``. When two implementations are compared they are timed
*interleaved* (A, B, A, B, ...), and the ratio reported is the median of the per-round ratios:
on a shared machine a burst of load then hits both sides of a round alike.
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

from jaxftc import layout as _layout

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results"
QUICK_OUT = DEFAULT_OUT / "quick"
"""Where ``--quick`` writes unless ``--out`` is given: never over the committed full results
(git-ignored)."""

# XLA:CPU runs each kernel of a loop body as a separate "thunk" (~0.1 us each); a loop whose
# buffers total less than ``xla_cpu_small_while_loop_byte_threshold`` (1 kB by default) is
# compiled into one kernel instead. Raising the threshold compiles the whole scan into one
# kernel: the per-step overhead disappears, which matters at small batch sizes.
FUSED_LOOP_FLAG = _layout.SINGLE_KERNEL_LOOPS
# Once a loop body's buffers exceed 512 bytes, XLA:CPU's thunk executor runs its independent
# kernels concurrently on the process's thread pool (one thread per core it may use). For the
# rollout's ~70 small kernels per step the hand-offs between threads cost more than they save: a
# worker pinned to one core (``sched_setaffinity``, one XLA device) runs them in sequence, and is
# also the equal-resources comparison with single-threaded NumPy.
# The `commands` mode: what jaxftc's commands set in their own processes, the fused loop and,
# on a CPU with AVX-512, 512-bit vectors (elsewhere it is `fused-loop`'s flags).
COMMANDS_FLAGS = _layout.command_xla_flags()
XLA_MODES = {
    "default": "",
    "fused-loop": FUSED_LOOP_FLAG,
    "one-core": "",
    "commands": COMMANDS_FLAGS,
}
PINNED_MODES = ("one-core",)
# `huge-pages`: `commands`' flags, and glibc's malloc asked (``GLIBC_TUNABLES``, glibc >= 2.35)
# to back the memory it maps with transparent huge pages (``madvise``; the kernel's THP mode
# must be ``madvise`` or ``always``). A process setting, made when the process starts, for
# arrays of tens of MB: each call's fresh output is then faulted in 2 MiB pages instead of
# 4 KiB ones (on this benchmark's 2-core VM a 64 MiB output costs ~50 ms of page faults with
# 4 KiB pages), and long streams are read across fewer page boundaries. Only the filter
# benchmark, whose streams are that large, runs it.
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
PROCESS_MODES = {"huge-pages": ("commands", {"GLIBC_TUNABLES": HUGE_PAGES_TUNABLE})}
"""Modes that are an XLA mode in a process started with more environment: ``mode -> (XLA
mode, variables appended to the user's own)``."""
HUGE_PAGES_NOTE = (
    "`huge-pages`: `commands`' flags and `GLIBC_TUNABLES=" + HUGE_PAGES_TUNABLE + "` (glibc's "
    "malloc backs the memory it maps with transparent huge pages), a setting made when the "
    "process starts, for streams of tens of MB."
)
MODES_NOTE = (
    "XLA `default`: no flags; `fused-loop`: "
    f"`XLA_FLAGS={FUSED_LOOP_FLAG}` (the scan compiled into one kernel); `one-core`: no flags, "
    "the worker process pinned to one logical CPU (`sched_setaffinity`, 1 XLA device), so XLA "
    "runs a step's kernels in sequence on one thread, as NumPy does; `commands`: "
    f"`XLA_FLAGS={COMMANDS_FLAGS}`, what jaxftc's commands set in their processes "
    "(`jaxftc.layout`: `fused-loop` and, on a CPU with AVX-512, 512-bit vectors)."
)


def xla_env(mode: str, devices: int) -> dict[str, str]:
    """Environment of a worker process: ``devices`` XLA CPU devices (1 in a pinned mode) and the
    ``mode`` flags."""
    devices = 1 if mode in PINNED_MODES else devices
    xla_mode, extra = PROCESS_MODES.get(mode, (mode, {}))
    flags = f"--xla_force_host_platform_device_count={devices} {XLA_MODES[xla_mode]}".strip()
    env = {"XLA_FLAGS": flags}
    for name, value in extra.items():
        env[name] = ":".join(v for v in (os.environ.get(name, ""), value) if v)
    return env


def huge_pages_in_use() -> dict:
    """This process's ``GLIBC_TUNABLES``, the kernel's THP mode and how much of its anonymous
    memory is in huge pages now (``AnonHugePages``, KiB; Linux), as evidence of what a
    ``huge-pages`` worker ran with."""
    out = {"glibc_tunables": os.environ.get("GLIBC_TUNABLES", "")}
    try:
        out["thp_enabled"] = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text().strip()
        for line in Path("/proc/self/smaps_rollup").read_text().splitlines():
            if line.startswith("AnonHugePages:"):
                out["anon_huge_pages_kib"] = int(line.split()[1])
    except OSError:  # not Linux, or no THP
        pass
    return out


def resources(mode: str) -> str:
    """What the ``jaxftc 1 dev`` column of a mode may use, against NumPy's one core."""
    if mode in PINNED_MODES:
        return "one core each"
    return "1 XLA device whose thread pool spans all cores, NumPy one core"


def pin_to_one_core() -> int | None:
    """Restrict this process to one logical CPU (the lowest it may use); returns it, or None
    where the OS has no ``sched_setaffinity``. Must run before JAX starts its thread pool."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def set_host_devices(n: int) -> None:
    """Ask XLA for ``n`` CPU devices; must run before ``jax`` is imported."""
    if "jax" in sys.modules:
        raise RuntimeError("set_host_devices must be called before importing jax")
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    flags.append(f"--xla_force_host_platform_device_count={n}")
    os.environ["XLA_FLAGS"] = " ".join(flags)


class _Parser(argparse.ArgumentParser):
    def parse_args(self, *args, **kwargs):
        ns = super().parse_args(*args, **kwargs)
        if getattr(ns, "out", "") is None:
            ns.out = QUICK_OUT if getattr(ns, "quick", False) else DEFAULT_OUT
        return ns


def parser(description: str) -> argparse.ArgumentParser:
    """The common options; ``--out`` defaults to :data:`DEFAULT_OUT`, or :data:`QUICK_OUT`
    with ``--quick`` (a quick run never overwrites the committed full results)."""
    p = _Parser(description=description)
    p.add_argument("--quick", action="store_true", help="small sizes, few repeats (seconds)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="directory of the results (default benchmarks/results; with --quick "
        "benchmarks/results/quick)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the JSON result here")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats (default 3/5)")
    p.add_argument("--worker", type=str, default=None, help=argparse.SUPPRESS)
    return p


def median(xs: Sequence[float]) -> float:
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


def interleaved(fns: dict[str, Callable[[], Any]], repeats: int, warmup: bool = True):
    """Time each zero-argument callable ``repeats`` times, round-robin. Returns
    ``{name: [seconds, ...]}``; each call's result is passed to ``block_until_ready``."""
    if warmup:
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
    """The size ``k`` (``k0 <= k <= k_max``) that makes ``fn(k)`` take about ``budget`` s,
    from one timed call at ``k0``."""
    t0 = time.perf_counter()
    block(fn(k0))
    per = (time.perf_counter() - t0) / k0
    return int(max(k0, min(k_max, budget / max(per, 1e-12))))


def paired_ratio(slow: Sequence[float], fast: Sequence[float]) -> float:
    """Median over rounds of ``slow_time / fast_time`` (both per unit of work)."""
    return median([s / f for s, f in zip(slow, fast, strict=True)])


def goal(name: str, value: float, threshold: float, unit: str, where: str = "") -> dict:
    """A must-show goal: ``value >= threshold``, with a one-line verdict."""
    ok = bool(value >= threshold)
    line = (
        f"GOAL {'PASS' if ok else 'FAIL'}: {name}: {value:.3g}{unit} "
        f"({'>=' if ok else '<'} {threshold:g}{unit}){' ' + where if where else ''}"
    )
    return dict(goal=name, value=value, threshold=threshold, passed=ok, line=line)


def ratio_goal(name: str, rows: Sequence[dict], threshold: float, mode: str) -> dict:
    """Goal ``ratio_jax_1_numpy >= threshold`` at every batch of ``rows`` (one mode, one dtype):
    the worst batch is the value; the line lists where it holds and where not."""
    worst = min(rows, key=lambda r: r["ratio_jax_1_numpy"])
    passing = [r["batch"] for r in rows if r["ratio_jax_1_numpy"] >= threshold]
    failing = [r["batch"] for r in rows if r["ratio_jax_1_numpy"] < threshold]
    where = f"(min over B, at B = {worst['batch']}; {resources(mode)})"
    if failing:
        where += f"; >= {threshold:g}x at B = {passing}, below at B = {failing}"
    return goal(f"{name} (XLA {mode})", worst["ratio_jax_1_numpy"], threshold, "x", where)


def per_mode_line(title: str, per_mode: dict[str, dict[int, float]]) -> str:
    """``- title, mode vs mode vs ...: B=..: a vs b vs ..`` from ``{mode: {batch: value}}``."""
    modes = list(per_mode)
    batches = per_mode[modes[0]]
    return (
        f"- {title}, "
        + " vs ".join(modes)
        + ": "
        + ", ".join(
            f"B={b}: " + " vs ".join(f"{per_mode[m][b]:.0f}" for m in modes) for b in batches
        )
    )


MODE_STYLES = {
    "default": "-",
    "fused-loop": "--",
    "one-core": ":",
    "commands": "-.",
    "huge-pages": (0, (1, 1, 4, 1)),
}


def plot_modes(
    ax,
    results: dict,
    dtype: str,
    name: str,
    ndev: int,
    key: str = "rate_jax",
    markers: str = "os",
    colors: tuple[str, str] = ("C0", "C2"),
) -> None:
    """The ``{key}_1`` (and ``{key}_n``) curves of every mode of ``results[dtype, mode]``."""
    for mode, style in MODE_STYLES.items():
        if (dtype, mode) not in results:
            continue
        rs = results[dtype, mode]["rows"]
        ax.plot(
            [r["batch"] for r in rs],
            [r[f"{key}_1"] for r in rs],
            marker=markers[0],
            linestyle=style,
            c=colors[0],
            label=f"{name} 1 dev, {mode}",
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


def fmt(x: float, digits: int = 3) -> str:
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


def provenance(dtype: str | Sequence[str] | None = None) -> dict:
    """Machine, CPU, versions and devices (``jaxftc.provenance``), plus the load average, which
    says how shared the machine was while the benchmark ran."""
    import jax

    from jaxftc import provenance as pv

    return dict(
        machine=pv.machine(),
        versions=pv.versions(),
        devices=[str(d) for d in jax.devices()],
        dtype=dtype,
        load_average=os.getloadavg(),
        cpus_allowed=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        time=time.strftime("%Y-%m-%d %H:%M:%S %z"),
    )


def machine_line(prov: dict) -> str:
    m = prov["machine"]
    v = prov["versions"]
    la = prov.get("load_average")
    load = f", load average {la[0]:.1f}/{la[1]:.1f}/{la[2]:.1f}" if la else ""
    return (
        f"{m['cpu']}, {m['logical_cores']} logical cores, {m['platform']}; "
        f"jax {v.get('jax')}, jaxlib {v.get('jaxlib')}, numpy {v.get('numpy')}, "
        f"control {v.get('control')}, Python {v.get('python')}{load}"
    )


def write_outputs(
    out_dir: Path, stem: str, markdown: str, payload: dict, json_path: Path | None, figure=None
) -> list[Path]:
    """Write ``stem.md``, ``stem.json`` and ``stem.png`` (if ``figure``) under ``out_dir``,
    and the JSON also at ``json_path``. Returns the paths written."""
    from jaxftc.provenance import atomic_write_bytes, write_json

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{stem}.md", out_dir / f"{stem}.json"]
    atomic_write_bytes(paths[0], (markdown.rstrip() + "\n").encode())
    write_json(paths[1], payload)
    if json_path is not None:
        write_json(json_path, payload)
        paths.append(json_path)
    if figure is not None:
        png = out_dir / f"{stem}.png"
        figure.savefig(png, dpi=120, bbox_inches="tight")
        paths.append(png)
    return paths


def run_worker(
    script: Path, spec: dict, env: dict[str, str] | None = None, pin: bool = False
) -> dict:
    """Run ``script --worker SPEC_JSON`` in a fresh interpreter (its own XLA flags and x64
    setting), pinned to one core if ``pin``, and return the JSON object it prints on its last
    stdout line."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    proc = subprocess.run(
        [sys.executable, str(script), "--worker", json.dumps(spec)],
        env=full_env,
        stdout=subprocess.PIPE,
        text=True,
        check=False,
        preexec_fn=pin_to_one_core if pin else None,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"worker {script.name} {spec} failed with exit code {proc.returncode}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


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


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
