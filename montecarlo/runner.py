"""Run a Monte Carlo into a directory: claim it, compute the missing chunks, write the outputs."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

import jaxftc
from jaxftc import estimators
from jaxftc.layout import (
    layout_text,
    loops_text,
    pin_every_thread,
    single_kernel_loops_in_effect,
    wide_vectors_in_effect,
)
from jaxftc.provenance import record, write_json

from . import report, store
from .config import MonteCarloConfig
from .engine import METRICS, Engine, decimation, envelope_kinds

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
    from jaxftc.commandline import batch_bytes, check_memory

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
    resume: bool = False,
    progress: bool = True,
    max_chunks: int | None = None,
    check_interrupt: Callable[[], None] | None = None,
    others: Callable[[], bool] | None = None,
    processes: int = 1,
    release: Callable[[], None] | None = None,
    plots_elsewhere: bool = False,
    compile_for_others: bool = False,
) -> dict[str, Any]:
    """Compute (or complete) a Monte Carlo in ``directory``.

    Args:
        cfg: the validated configuration.
        directory: output directory (claimed with :func:`store.claim`).
        resume: the directory must already hold this configuration.
        progress: tqdm progress bar on stderr (runs/s and ETA).
        max_chunks: stop after computing this many new chunks (tests of interruption).
        check_interrupt: called between stages (after each saved chunk, between the output
            files), where stopping is safe: no computation is in flight and what is finished
            is on disk. It raises (``KeyboardInterrupt``) to stop
            (:class:`jaxftc.commandline.SafeInterrupts`).
        others: in one process of several on this machine that share the chunks
            (:func:`work`): ``True`` while the others still compute. This process claims
            chunks like them, then waits for them, computes any chunk a process left
            unfinished, and writes the outputs from the chunks on disk.
        processes: how many processes share the chunks (for the progress line and
            ``run.json``).
        release: called once every chunk is done (with ``plots_elsewhere``, once the others
            have exited): gives this process back every core (it was pinned to one while the
            chunks were computed) for the outputs.
        plots_elsewhere: one of ``others`` draws figures from the chunks on disk (:func:`work`
            with ``plots=True``) while this process writes the CSV and the statistics, then
            draws figures from the last one, each figure claimed by one of the two
            (:func:`store.claim_figure`): the plots (mostly Python, holding the GIL) and the
            statistics run on two cores, not in two threads of one process. This process then
            waits for that record (:func:`store.plots_record`) or for the others to exit, and
            draws any figure none recorded (that process stopped or failed first).
        compile_for_others: the others wait for this process to compile the chunk program,
            and load it from the persistent compilation cache (:func:`work` with
            ``compiled_elsewhere``): this process compiles it on every core (it was started
            with :func:`jaxftc.layout.pin_first` ``now=False``), then pins itself
            (:func:`jaxftc.layout.pin_every_thread`) and marks it
            (:func:`store.mark_compiled`). One compile on two cores instead of one on each:
            every process starts its first chunk sooner.

    Returns:
        The summary (also in ``summary.json``), or ``{"complete": False, ...}`` when stopped
        early by ``max_chunks``.
    """
    directory = Path(directory)
    main = jax.process_index() == 0
    check = check_interrupt or (lambda: None)
    if main:
        store.claim(directory, cfg, resume)
    t_start = time.perf_counter()
    engine = _engine(cfg)
    c, n = engine.chunk_size, cfg.runs
    bounds = chunk_bounds(n, c)
    n_chunks = len(bounds)
    results, missing = {}, []
    for k in range(n_chunks):
        got = store.load_chunk(directory, k, *bounds[k])
        if got is not None:
            results[k] = got
        else:
            missing.append(k)
    check()
    layout = layout_text(processes, len(engine.devices))
    if progress and main:
        print(
            f"montecarlo: {n} runs x {len(cfg.compensators)} compensators, {layout}, "
            f"{loops_text()} -> {directory}",
            file=sys.stderr,
            flush=True,
        )
    t0 = time.perf_counter()
    if missing:
        engine.compile()
    if missing and compile_for_others:
        pin_every_thread()  # compiled on every core; computes on one
        store.mark_compiled(directory)  # removed when the chunk loop ends (below)
    compile_s = time.perf_counter() - t0
    done_before = sum(r.index.size for r in results.values())
    bar = None
    if progress and main:
        from tqdm import tqdm

        bar = tqdm(total=n, initial=done_before, unit="run", file=sys.stderr, smoothing=0.1)
        bar.set_postfix_str(f"compile {compile_s:.1f}s")
    shared = jax.process_count() == 1  # chunks claimed through files: other processes may share

    def on_disk() -> int:
        return sum(
            b - a for k, (a, b) in enumerate(bounds) if store.chunk_path(directory, k).exists()
        )

    def show():
        if bar is not None:
            bar.update(max((on_disk() if shared else done_runs()) - bar.n, 0))

    def done_runs() -> int:
        return sum(r.index.size for r in results.values())

    if main and missing:
        _preload_tail()
    t1 = time.perf_counter()
    computed = 0
    try:
        check()
        for k in missing:
            if max_chunks is not None and computed >= max_chunks:
                break
            if shared and not store.claim_chunk(directory, k):
                continue
            res = engine.run_chunk(*bounds[k])
            if main:
                store.save_chunk(directory, k, res)
            results[k] = res
            computed += 1
            show()
            check()
        if max_chunks is None or computed < max_chunks:
            while others is not None and others() and store.chunks_left(directory, n_chunks):
                show()
                check()
                time.sleep(0.05)
            # Chunks other processes saved, and any that one claimed and did not finish (or
            # a stale file of another chunk size): read, or computed here.
            for k in range(n_chunks):
                if k in results:
                    continue
                got = store.load_chunk(directory, k, *bounds[k]) if shared else None
                if got is None:
                    got = engine.run_chunk(*bounds[k])
                    if main:
                        store.save_chunk(directory, k, got)
                    computed += 1
                results[k] = got
                show()
                check()
    finally:
        if bar is not None:
            bar.close()
        if compile_for_others:  # every chunk is done, or none will be here (interrupted)
            store.compiled_mark(directory).unlink(missing_ok=True)
    compute_s = time.perf_counter() - t1
    new_runs = done_runs() - done_before
    if len(results) < n_chunks:
        return {"complete": False, "chunks_done": len(results), "chunks": n_chunks}
    t_tail = time.perf_counter()
    if progress and main:
        print(
            f"montecarlo: chunks done in {compute_s:.1f} s; now the statistics, runs.csv, "
            f"summary.json and the plots -> {directory}",
            file=sys.stderr,
            flush=True,
        )
    tail = {}
    if release is not None and not plots_elsewhere:
        release()
    result = store.concatenate(list(results.values()))
    env = _envelope(result, engine)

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
    if main and plots_elsewhere:
        # Pinned to one core, beside the process drawing figures on the other: in turn.
        csv()
        summary = statistics()
        check()
        figures = _shared_figures(directory, cfg, result, env, tail, others, release, check)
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
    plots = report.written(figures) if main else []
    if main:
        write_json(directory / "summary.json", summary)
        check()
        write_json(
            directory / "run.json",
            record(
                cfg.scenario,
                seed=cfg.seed,
                montecarlo=cfg.to_dict()["montecarlo"],
                dtype=cfg.dtype,
                layout=layout,
                single_kernel_loops=single_kernel_loops_in_effect(),
                wide_vectors=wide_vectors_in_effect(),
                devices=[str(d) for d in engine.devices],
                processes=jax.process_count() if jax.process_count() > 1 else processes,
                chunk_size=c,
                chunks=n_chunks,
                resumed_chunks=n_chunks - len(missing),
                chunks_computed_here=computed,
                compile_s=compile_s,
                # The others loaded the chunk program this process compiled (on every core).
                compiled_for_others=bool(missing) and compile_for_others,
                compute_s=compute_s,
                wall_s=time.perf_counter() - t_start,
                after_chunks_s=time.perf_counter() - t_tail,
                after_chunks=tail,
                runs_computed=new_runs,
                runs_per_s=new_runs / compute_s if compute_s > 0 else None,
                closed_loop_steps_per_s=(
                    new_runs * len(cfg.compensators) * cfg.scenario.n_steps / compute_s
                    if compute_s > 0
                    else None
                ),
                plots=plots,
            ),
        )
    return summary


def _shared_figures(directory, cfg, result, env, tail, others, release, check) -> dict:
    """:func:`run`'s figures with ``plots_elsewhere``: those this process claims first, from the
    last one; then, once the other process has recorded its own or exited, any figure neither
    drew. Returns ``{figure: file or None}`` of all of them; times and who drew each go in
    ``tail``."""
    t = time.perf_counter()
    figures = report.plots(
        directory,
        cfg,
        result,
        env,
        take=lambda name: store.claim_figure(directory, name),
        reverse=True,
    )
    tail["plots_s"] = time.perf_counter() - t
    check()
    # Until the figures drawn elsewhere are recorded (not the process's exit, which takes a
    # further ~0.3 s: it overlaps the rest here) or no other process is left.
    _wait_while(
        lambda: others is not None and others() and not store.plots_record(directory).exists(),
        check,
    )
    if release is not None:  # kept to its core until now: the plots had the other one
        release()
    recorded = _read_plots_record(directory)
    theirs = {} if recorded is None else recorded["figures"]
    drawn = theirs | figures
    # Any figure neither drew (the other process stopped or failed first): here.
    figures |= report.plots(directory, cfg, result, env, take=lambda n: n not in drawn)
    by = {n: 0 for n in figures} | {n: recorded["process"] for n in theirs}
    tail["figures_by_process"] = {n: by[n] for n in report.FIGURES if n in by}
    if recorded is not None:
        tail["plots_elsewhere_s"] = recorded["plots_s"]
    store.clear_claims(directory)  # the figures' claims and the record: done with
    return theirs | figures


def _preload_tail(plots: bool = True, statistics: bool = True) -> None:
    """Import what the outputs need (matplotlib for ``plots``, SciPy's statistics for
    ``statistics``) in a thread while the chunks compute: the main thread waits in XLA with the
    GIL released, and the imports (seconds) then leave the time after the last chunk."""
    import threading

    def load():
        try:
            if plots:
                import matplotlib

                matplotlib.use("Agg")
                import matplotlib.pyplot  # noqa: F401
            if statistics:
                import scipy.stats  # noqa: F401
        except Exception:  # imported again, with its error, where it is used
            pass

    threading.Thread(target=load, name="jaxftc-preload", daemon=True).start()


def balanced_chunk(runs: int, chunk_size: int) -> int:
    """The chunk size actually used: the smallest that keeps the number of chunks of
    ``chunk_size`` (10,000 runs in chunks of 256: 40 chunks of 250, not 39 of 256 and a 41st
    padded with 240 runs computed for nothing). Results do not depend on it."""
    return -(-runs // -(-runs // chunk_size))


def chunk_bounds(runs: int, chunk: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of every chunk of ``chunk`` runs (the last one may be shorter)."""
    return [(a, min(a + chunk, runs)) for a in range(0, runs, chunk)]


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
    until none is left (one of the processes :func:`run` shares the chunks with).

    Args:
        plots: then wait for every chunk to be on disk and draw from them the figures this
            process claims first (:func:`store.claim_figure`), listed in
            :func:`store.plots_record` (the first process's ``plots_elsewhere``). Nothing is
            drawn or recorded where a chunk on disk is not this configuration's (the first
            process then draws every figure).
        process: this process's number among those sharing the chunks (in the record).
        compiled_elsewhere: the first process compiles the chunk program (:func:`run` with
            ``compile_for_others``): trace and lower it meanwhile, wait for its mark
            (:func:`store.compiled_mark`), then load it from the persistent compilation cache.

    Returns:
        How many chunks this process computed.
    """
    directory = Path(directory)
    check = check_interrupt or (lambda: None)
    engine = _engine(cfg)
    computed = 0
    bounds = chunk_bounds(cfg.runs, engine.chunk_size)
    if compiled_elsewhere and store.chunks_left(directory, len(bounds)):
        engine.lower()
        # (the mark is gone again once every chunk is done)
        _wait_while(
            lambda: (
                not store.compiled_mark(directory).exists()
                and store.chunks_left(directory, len(bounds))
            ),
            check,
            0.01,
        )
    for k, (start, stop) in enumerate(bounds):
        if store.claim_chunk(directory, k):
            store.save_chunk(directory, k, engine.run_chunk(start, stop))
            computed += 1
            if plots and computed == 1:  # once compiled: the import then runs beside XLA
                _preload_tail(statistics=False)
            check()
    if plots:
        _wait_while(lambda: store.chunks_left(directory, len(bounds)), check)
        t = time.perf_counter()
        parts = [store.load_chunk(directory, k, *b) for k, b in enumerate(bounds)]
        if all(part is not None for part in parts):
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
        check()
    return computed


def _wait_while(busy: Callable[[], bool], check: Callable[[], None], period: float = 0.02) -> None:
    """Poll ``busy()`` every ``period`` seconds until it is false, calling ``check`` before each
    sleep (it raises to stop: an interrupt, or the first process gone)."""
    while busy():
        check()
        time.sleep(period)


def _read_plots_record(directory: Path) -> dict | None:
    import json

    try:
        recorded = json.loads(store.plots_record(directory).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(recorded, dict) or not isinstance(recorded.get("figures"), dict):
        return None
    return recorded
