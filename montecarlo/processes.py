"""The process layout around a Monte Carlo's pipeline (:func:`montecarlo.runner.run`): which
process computes a chunk, and which one draws a figure.

One process alone computes every chunk not on disk and draws every figure. Several processes
of one machine (:mod:`montecarlo.cli`, :class:`jaxftc.cli.layout.LocalProcesses`) share the output
directory: each claims a chunk through its file before computing it
(:func:`~montecarlo.store.claim_chunk`); the first one compiles the chunk program for all of
them, waits for the others, computes any chunk one left unfinished, and shares the figures with
one of them (:func:`~montecarlo.store.claim_figure`). :func:`montecarlo.runner.work` is the
others' side. A run's results depend on its index only, so none of this changes them.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jax

from jaxftc.cli.layout import layout_text, pin_every_thread

from . import report, store
from .config import MonteCarloConfig
from .engine import ChunkResult, Engine


@dataclass(frozen=True)
class Processes:
    """This process's place among the processes sharing a Monte Carlo on this machine (the
    first process's side). ``Processes()``: this process alone.

    Attributes:
        count: how many processes share the chunks (in the progress line and ``run.json``).
        others: ``True`` while the others still compute; ``None``: there are none. This
            process claims chunks like them, then waits for them, computes any chunk a process
            left unfinished, and writes the outputs from the chunks on disk.
        release: called once every chunk is done (with ``plots_elsewhere``, once the figures
            drawn elsewhere are recorded or the others have exited): gives this process back
            every core (it was pinned to one while the chunks were computed) for the outputs.
        plots_elsewhere: one of ``others`` draws figures from the chunks on disk
            (:func:`montecarlo.runner.work` with ``plots=True``) while this process writes the
            CSV and the statistics, then draws figures from the last one, each figure claimed
            by one of the two (:func:`store.claim_figure`): the plots (mostly Python, holding
            the GIL) and the statistics run on two cores, not in two threads of one process.
            This process then waits for that record (:func:`store.plots_record`) or for the
            others to exit, and draws any figure none recorded (that process stopped or failed
            first).
        compile_for_others: the others wait for this process to compile the chunk program, and
            load it from the persistent compilation cache (:func:`montecarlo.runner.work` with
            ``compiled_elsewhere``): this process compiles it on every core (it was started
            with :func:`jaxftc.cli.layout.pin_first` ``now=False``), then pins itself
            (:func:`jaxftc.cli.layout.pin_every_thread`) and marks it
            (:func:`store.mark_compiled`). One compile on two cores instead of one on each:
            every process starts its first chunk sooner.
    """

    count: int = 1
    others: Callable[[], bool] | None = None
    release: Callable[[], None] | None = None
    plots_elsewhere: bool = False
    compile_for_others: bool = False

    @classmethod
    def beside(cls, local, count: int) -> Processes:
        """The first process of ``count``, beside ``local``: the
        :class:`jaxftc.cli.layout.LocalProcesses` it started (``None``: none, it is alone)."""
        if local is None:
            return cls(count)
        return cls(
            count,
            others=local.running,
            release=local.release,
            plots_elsewhere=True,
            compile_for_others=local.pin_later,
        )

    def text(self, devices: int) -> str:
        """The layout in words, with ``devices`` XLA devices (progress line, ``run.json``)."""
        return layout_text(self.count, devices)

    def others_running(self) -> bool:
        return self.others is not None and self.others()

    def compiled(self, directory: Path) -> None:
        """The chunk program is compiled: with ``compile_for_others``, pin this process to its
        core (it compiled on every core) and tell the others to load the program."""
        if self.compile_for_others:
            pin_every_thread()
            store.mark_compiled(directory)

    def chunks_over(self, directory: Path) -> None:
        """Every chunk is done, or none more will be here (stopped): drop the compile mark."""
        if self.compile_for_others:
            store.compiled_mark(directory).unlink(missing_ok=True)

    def release_for_outputs(self) -> None:
        """Give this process back its cores for the outputs, unless it shares the figures (then
        :meth:`shared_figures` does, once they are drawn)."""
        if self.release is not None and not self.plots_elsewhere:
            self.release()

    def shared_figures(
        self,
        directory: Path,
        cfg: MonteCarloConfig,
        result: ChunkResult,
        env,
        tail: dict,
        check: Callable[[], None],
    ) -> dict:
        """The figures with ``plots_elsewhere``: those this process claims first, from the last
        one; then, once the other process has recorded its own or exited, any figure neither
        drew.

        Args:
            env: the envelope for :func:`report.plots`, or ``None``.
            tail: ``run.json``'s ``after_chunks``: gets the seconds taken and who drew each.

        Returns:
            ``{figure: file or None}`` of all of them.
        """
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
        wait_while(
            lambda: self.others_running() and not store.plots_record(directory).exists(), check
        )
        if self.release is not None:  # kept to its core until now: the plots had the other one
            self.release()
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


class Chunks:
    """The chunks of a Monte Carlo in its directory, each computed once: read back from disk (a
    resumed run), computed here, or computed by another process sharing the directory.

    Args:
        directory: the output directory, claimed (:func:`store.claim`).
        engine: the chunk program; its ``chunk_size`` cuts the runs into chunks.
        runs: how many runs.
        main: this process writes the chunk files (process 0 of a ``jax.distributed`` run).

    Attributes:
        bounds: ``(start, stop)`` of every chunk (:func:`store.chunk_bounds`).
        results: ``{chunk: ChunkResult}`` of the chunks done, here or elsewhere.
        missing: the chunks that were not on disk at the start.
        computed: how many chunks this process computed.
        compile_s: seconds spent compiling the chunk program (0 when nothing was missing).
        compute_s: seconds spent computing the chunks and waiting for the other processes'.
    """

    def __init__(self, directory: Path, engine: Engine, runs: int, main: bool = True):
        self.directory, self.engine, self.runs, self.main = Path(directory), engine, runs, main
        self.bounds = store.chunk_bounds(runs, engine.chunk_size)
        self.results: dict[int, ChunkResult] = {}
        for k, (start, stop) in enumerate(self.bounds):
            got = store.load_chunk(directory, k, start, stop)
            if got is not None:
                self.results[k] = got
        self.missing = [k for k in range(len(self.bounds)) if k not in self.results]
        self._resumed_runs = self._runs_done()
        self.computed = 0
        self.compile_s = self.compute_s = 0.0
        # Without jax.distributed, each chunk is claimed through a file: other processes of
        # this machine may share the directory. With it, every process computes a shard of
        # every chunk.
        self.claimed = jax.process_count() == 1

    @property
    def complete(self) -> bool:
        return len(self.results) == len(self.bounds)

    @property
    def runs_computed(self) -> int:
        """Runs of the chunks computed since the start, here or elsewhere."""
        return self._runs_done() - self._resumed_runs

    def compute(
        self,
        processes: Processes,
        check: Callable[[], None],
        max_chunks: int | None = None,
        progress: bool = False,
    ) -> None:
        """Compile the chunk program (when a chunk is missing), compute every missing chunk
        this process claims, then wait for the other processes and read the chunks they saved,
        computing here any that one left unfinished.

        Args:
            processes: where the others are.
            check: called after every chunk, where stopping is safe (it raises to stop).
            max_chunks: stop after computing this many chunks (before waiting for others).
            progress: tqdm progress bar on stderr (runs/s and ETA).
        """
        t = time.perf_counter()
        if self.missing:
            self.engine.compile()
            processes.compiled(self.directory)
        self.compile_s = time.perf_counter() - t
        bar = self._progress_bar() if progress else None
        if self.main and self.missing:
            preload_tail()
        t = time.perf_counter()
        try:
            check()
            for k in self.missing:
                if max_chunks is not None and self.computed >= max_chunks:
                    break
                if self.claimed and not store.claim_chunk(self.directory, k):
                    continue  # another process computes it
                self._compute(k)
                self._show(bar)
                check()
            if max_chunks is None or self.computed < max_chunks:
                self._collect(processes, bar, check)
        finally:
            if bar is not None:
                bar.close()
            processes.chunks_over(self.directory)
        self.compute_s = time.perf_counter() - t

    def _collect(self, processes: Processes, bar, check: Callable[[], None]) -> None:
        while processes.others_running() and store.chunks_left(self.directory, len(self.bounds)):
            self._show(bar)
            check()
            time.sleep(0.05)
        # Chunks other processes saved, and any that one claimed and did not finish (or a stale
        # file of another chunk size): read, or computed here.
        for k, (start, stop) in enumerate(self.bounds):
            if k in self.results:
                continue
            got = store.load_chunk(self.directory, k, start, stop) if self.claimed else None
            if got is None:
                self._compute(k)
            else:
                self.results[k] = got
            self._show(bar)
            check()

    def _compute(self, k: int) -> None:
        result = self.engine.run_chunk(*self.bounds[k])
        if self.main:
            store.save_chunk(self.directory, k, result)
        self.results[k] = result
        self.computed += 1

    def _runs_done(self) -> int:
        return sum(r.index.size for r in self.results.values())

    def _progress_bar(self):
        from tqdm import tqdm

        bar = tqdm(
            total=self.runs, initial=self._resumed_runs, unit="run", file=sys.stderr, smoothing=0.1
        )
        bar.set_postfix_str(f"compile {self.compile_s:.1f}s")
        return bar

    def _show(self, bar) -> None:
        if bar is None:
            return
        if self.claimed:  # counted on disk: the other processes' chunks too
            done = sum(
                b - a
                for k, (a, b) in enumerate(self.bounds)
                if store.chunk_path(self.directory, k).exists()
            )
        else:
            done = self._runs_done()
        bar.update(max(done - bar.n, 0))


def preload_tail(plots: bool = True, statistics: bool = True) -> None:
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


def wait_while(busy: Callable[[], bool], check: Callable[[], None], period: float = 0.02) -> None:
    """Poll ``busy()`` every ``period`` seconds until it is false, calling ``check`` before each
    sleep (it raises to stop: an interrupt, or the first process gone)."""
    while busy():
        check()
        time.sleep(period)


def _read_plots_record(directory: Path) -> dict | None:
    try:
        recorded = json.loads(store.plots_record(directory).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(recorded, dict) or not isinstance(recorded.get("figures"), dict):
        return None
    return recorded
