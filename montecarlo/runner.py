"""A Monte Carlo as its pipeline: the engine (draws and rollouts, compiled), its chunks, the
statistics and the report; the process layout around it (:mod:`montecarlo.processes`)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

import jaxftc
from jaxftc import estimators
from jaxftc.cli.layout import (
    loops_text,
    single_kernel_loops_in_effect,
    wide_vectors_in_effect,
)
from jaxftc.cli.provenance import record, write_json

from . import report, store
from .config import MonteCarloConfig
from .engine import METRICS, ChunkResult, Engine, decimation, envelope_kinds
from .processes import Chunks, Processes, preload_tail, wait_while
from .store import balanced_chunk, chunk_bounds

MAX_RUNS = 2**32
"""Runs of one Monte Carlo: run indices are 32-bit (``fold_in(root_key, i)``, uint32)."""


def check_resources(cfg: MonteCarloConfig, n_devices: int = 1, processes: int = 1) -> None:
    """Refuse, before anything is compiled, a Monte Carlo that cannot fit in memory.

    Estimates, in the order they are held: every run's results (draws, metrics, statuses;
    kept per chunk and concatenated), and each process's chunk in flight: ``chunk_size`` runs
    of every compensator, unrecorded, plus the envelope's decimated recording of them (the
    recording is part of every chunk's program).

    Raises:
        ScenarioError: one line saying how much is needed and which option lowers it.
    """
    from jaxftc import ScenarioError
    from jaxftc.cli.commandline import batch_bytes, check_memory

    s, n = cfg.scenario, cfg.runs
    chunk = -(-cfg.chunk_size // n_devices) * n_devices
    k = len(cfg.compensators)
    per_run = 8 * (1 + len(cfg.distribution.to_dict()) + (len(METRICS) + 1) * k)
    results = 3 * n * per_run  # chunks, their concatenation, the CSV's columns
    check_memory(results, f"the results of {n} runs", "lower --runs (montecarlo.runs)")
    working = results + processes * batch_bytes(s, chunk * k)
    check_memory(
        working,
        f"a chunk of {chunk} runs of {s.n_steps:.3g} samples",
        "lower --chunk-size or montecarlo.duration",
    )
    if min(cfg.envelope_runs, n) and envelope_kinds(cfg.compensators):
        kept = -(-s.n_steps // decimation(s.n_steps, cfg.envelope_samples))
        itemsize = 8 if cfg.dtype == "float64" else 4
        # time, estimate and friction per kept sample, for every loop of the chunk
        recorded = processes * chunk * k * kept * 3 * itemsize
        check_memory(
            working + recorded,
            f"the envelope (each chunk's runs recorded at {kept} samples)",
            "lower montecarlo.envelope_samples (or montecarlo.envelope_runs = 0)",
        )
    if n + chunk > MAX_RUNS:
        raise ScenarioError(
            f"montecarlo.runs = {n} with chunk_size = {chunk}: more run indices than a Monte "
            f"Carlo has ({MAX_RUNS}: they are 32-bit); lower --runs or --chunk-size"
        )


def run(
    cfg: MonteCarloConfig,
    directory: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    max_chunks: int | None = None,
    check_interrupt: Callable[[], None] | None = None,
    processes: Processes | None = None,
) -> dict[str, Any]:
    """Compute (or complete) a Monte Carlo in ``directory``: the runs' draws and rollouts (the
    engine), in chunks saved as they are done, then the statistics and the report.

    Args:
        cfg: the validated configuration.
        directory: output directory (claimed with :func:`store.claim`).
        resume: the directory must already hold this configuration; its chunks are kept.
        progress: tqdm progress bar on stderr (runs/s and ETA).
        max_chunks: stop after computing this many new chunks (tests of interruption).
        check_interrupt: called between stages (after each saved chunk, between the output
            files), where stopping is safe: no computation is in flight and what is finished
            is on disk. It raises (``KeyboardInterrupt``) to stop
            (:class:`jaxftc.cli.commandline.SafeInterrupts`).
        processes: the other processes of this machine sharing the chunks and the figures
            (:class:`~montecarlo.processes.Processes`); default: none.

    Returns:
        The summary (also in ``summary.json``), or ``{"complete": False, ...}`` when stopped
        early by ``max_chunks``.
    """
    directory, processes = Path(directory), processes or Processes()
    check = check_interrupt or _carry_on
    main = jax.process_index() == 0
    tell = progress and main
    if main:
        store.claim(directory, cfg, resume)
    started = time.perf_counter()
    engine = _engine(cfg)
    chunks = Chunks(directory, engine, cfg.runs, main)  # those on disk are kept
    check()
    _say(
        tell,
        f"{cfg.runs} runs x {len(cfg.compensators)} compensators, "
        f"{processes.text(len(engine.devices))}, {loops_text()} -> {directory}",
    )
    chunks.compute(processes, check, max_chunks, progress=tell)
    if not chunks.complete:
        return {"complete": False, "chunks_done": len(chunks.results), "chunks": len(chunks.bounds)}
    tail_started = time.perf_counter()
    _say(
        tell,
        f"chunks done in {chunks.compute_s:.1f} s; now the statistics, runs.csv, "
        f"summary.json and the plots -> {directory}",
    )
    processes.release_for_outputs()
    result = store.concatenate(list(chunks.results.values()))
    summary, plots, tail = _outputs(
        directory, cfg, result, _envelope(result, engine), processes, check, main
    )
    if main:
        write_json(directory / "summary.json", summary)
        check()
        write_json(
            directory / "run.json",
            _record(cfg, engine, chunks, processes, plots, tail, started, tail_started),
        )
    return summary


def _carry_on() -> None:
    """No interrupt to check for."""


def _say(tell: bool, line: str) -> None:
    if tell:
        print(f"montecarlo: {line}", file=sys.stderr, flush=True)


def _outputs(
    directory: Path,
    cfg: MonteCarloConfig,
    result: ChunkResult,
    env,
    processes: Processes,
    check: Callable[[], None],
    main: bool,
) -> tuple[dict[str, Any], list[str], dict[str, Any]]:
    """The statistics (the summary) and, from process 0, ``runs.csv`` and the figures.

    Returns:
        ``(summary, figure files, seconds each took)`` (the last for ``run.json``).
    """
    tail = {}

    def statistics():
        t = time.perf_counter()
        out = report.summary(cfg, result)
        tail["statistics_s"] = time.perf_counter() - t
        return out

    def csv():
        t = time.perf_counter()
        report.write_csv(directory / "runs.csv", result, cfg.compensators)
        tail["csv_s"] = time.perf_counter() - t
        check()

    figures = {}
    if main and processes.plots_elsewhere:
        # Pinned to one core, beside the process drawing figures on the other: in turn.
        csv()
        summary = statistics()
        check()
        figures = processes.shared_figures(directory, cfg, result, env, tail, check)
    else:
        # The statistics (NumPy/SciPy, mostly without the GIL) in a thread beside the CSV and
        # the plots (mostly Python): on two cores the tail takes about the longer of the two.
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1, thread_name_prefix="jaxftc-statistics") as pool:
            pending = pool.submit(statistics)
            if main:
                csv()
                t = time.perf_counter()
                figures = report.plots(directory, cfg, result, env)
                tail["plots_s"] = time.perf_counter() - t
            summary = pending.result()
    check()
    return summary, report.written(figures) if main else [], tail


def _record(
    cfg: MonteCarloConfig,
    engine: Engine,
    chunks: Chunks,
    processes: Processes,
    plots: list[str],
    tail: dict[str, Any],
    started: float,
    tail_started: float,
) -> dict[str, Any]:
    """``run.json``: the configuration, the layout, what was computed here and how fast
    (``started``, ``tail_started``: :func:`time.perf_counter` before the engine and after the
    chunks)."""
    runs, compute_s = chunks.runs_computed, chunks.compute_s
    steps = runs * len(cfg.compensators) * cfg.scenario.n_steps
    return record(
        cfg.scenario,
        seed=cfg.seed,
        montecarlo=cfg.to_dict()["montecarlo"],
        dtype=cfg.dtype,
        layout=processes.text(len(engine.devices)),
        single_kernel_loops=single_kernel_loops_in_effect(),
        wide_vectors=wide_vectors_in_effect(),
        devices=[str(d) for d in engine.devices],
        processes=jax.process_count() if jax.process_count() > 1 else processes.count,
        chunk_size=engine.chunk_size,
        chunks=len(chunks.bounds),
        resumed_chunks=len(chunks.bounds) - len(chunks.missing),
        chunks_computed_here=chunks.computed,
        compile_s=chunks.compile_s,
        # The others loaded the chunk program this process compiled (on every core).
        compiled_for_others=bool(chunks.missing) and processes.compile_for_others,
        compute_s=compute_s,
        wall_s=time.perf_counter() - started,
        after_chunks_s=time.perf_counter() - tail_started,
        after_chunks=tail,
        runs_computed=runs,
        runs_per_s=runs / compute_s if compute_s > 0 else None,
        closed_loop_steps_per_s=steps / compute_s if compute_s > 0 else None,
        plots=plots,
    )


def _engine(cfg: MonteCarloConfig) -> Engine:
    # Under jax.distributed, build's own small computations (LQR, design checks) stay local.
    with jax.default_device(jax.local_devices()[0]):
        loop = jaxftc.build(cfg.scenario)
        for kind in cfg.compensators:
            if kind in estimators.names():
                estimators.check_channel(kind, loop.config.plant, loop.params.nominal)
    return Engine(
        loop,
        cfg.distribution,
        cfg.seed,
        balanced_chunk(cfg.runs, cfg.chunk_size),
        compensators=cfg.compensators,
        envelope_runs=min(cfg.envelope_runs, cfg.runs),
        envelope_samples=cfg.envelope_samples,
    )


def _envelope(result, engine: Engine):
    """``(time, error, ok)`` for :func:`report.plots` from the recorded runs, or ``None``."""
    env = result.envelope
    if env is None or not engine.envelope_kinds:
        return None
    kinds = engine.envelope_kinds
    return (
        env["time"],
        {k: env[f"error.{k}"] for k in kinds},
        {k: env[f"ok.{k}"].astype(bool) for k in kinds},
    )


def work(
    cfg: MonteCarloConfig,
    directory: str | Path,
    check_interrupt: Callable[[], None] | None = None,
    plots: bool = False,
    process: int | None = None,
    compiled_elsewhere: bool = False,
) -> int:
    """Compute chunks of the Monte Carlo in ``directory`` that no other process has claimed,
    until none is left (one of the processes :func:`run` shares the chunks with: the other
    side of :class:`~montecarlo.processes.Processes`).

    Args:
        plots: then wait for every chunk to be on disk and draw from them the figures this
            process claims first (:func:`store.claim_figure`), listed in
            :func:`store.plots_record` (the first process's ``plots_elsewhere``). Nothing is
            drawn or recorded where a chunk on disk is not this configuration's (the first
            process then draws every figure).
        process: this process's number among those sharing the chunks (in the record).
        compiled_elsewhere: the first process compiles the chunk program (its
            ``compile_for_others``): trace and lower it meanwhile, wait for its mark
            (:func:`store.compiled_mark`), then load it from the persistent compilation cache.

    Returns:
        How many chunks this process computed.
    """
    directory = Path(directory)
    check = check_interrupt or _carry_on
    engine = _engine(cfg)
    bounds = chunk_bounds(cfg.runs, engine.chunk_size)
    if compiled_elsewhere and store.chunks_left(directory, len(bounds)):
        engine.lower()
        # (the mark is gone again once every chunk is done)
        wait_while(
            lambda: (
                not store.compiled_mark(directory).exists()
                and store.chunks_left(directory, len(bounds))
            ),
            check,
            0.01,
        )
    computed = 0
    for k, (start, stop) in enumerate(bounds):
        if store.claim_chunk(directory, k):
            store.save_chunk(directory, k, engine.run_chunk(start, stop))
            computed += 1
            if plots and computed == 1:  # once compiled: the import then runs beside XLA
                preload_tail(statistics=False)
            check()
    if plots:
        wait_while(lambda: store.chunks_left(directory, len(bounds)), check)
        _figures_from_disk(directory, cfg, engine, bounds, process)
        check()
    return computed


def _figures_from_disk(directory: Path, cfg, engine: Engine, bounds, process: int | None) -> None:
    """:func:`work`'s figures: those it claims first, drawn from every chunk on disk, listed in
    :func:`store.plots_record`; none where a chunk is not this configuration's."""
    t = time.perf_counter()
    parts = [store.load_chunk(directory, k, *b) for k, b in enumerate(bounds)]
    if any(part is None for part in parts):
        return
    result = store.concatenate(parts)
    figures = report.plots(
        directory,
        cfg,
        result,
        _envelope(result, engine),
        take=lambda name: store.claim_figure(directory, name),
    )
    record = {"figures": figures, "plots_s": time.perf_counter() - t, "process": process}
    write_json(store.plots_record(directory), record)
