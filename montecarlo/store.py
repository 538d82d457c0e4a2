"""The output directory: its configuration, and one atomically written file per finished chunk.

Layout of ``DIR``::

    config.toml          the resolved configuration (``--config DIR/config.toml`` re-runs it)
    chunks/c000012.npz   runs [12 C, 13 C) of chunk size C: indices, draws, metrics, statuses
                         (and the envelope's recorded runs among them)
    chunks/c000012.claim while a process computes chunk 12 (processes share the chunks)
    chunks/compiled      once the first process has compiled the chunk program (the others
                         then load it from the persistent compilation cache)
    runs.csv, summary.json, run.json, *.png   written when every chunk is there

A directory is *ours* when it is empty or holds a ``config.toml`` equal to the requested
configuration; anything else is refused (never overwritten).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from jaxftc import ScenarioError
from jaxftc.cli import layout
from jaxftc.cli.provenance import atomic_write_bytes

from . import config as _config
from .engine import ChunkResult


def claim(directory: Path, cfg: _config.MonteCarloConfig, resume: bool) -> None:
    """Make ``directory`` the home of ``cfg``, or refuse.

    Raises:
        ScenarioError: the directory is not empty and holds another configuration, or
            ``resume`` and it holds no Monte Carlo.
    """
    directory = Path(directory)
    stored = directory / "config.toml"
    flag = "--resume" if resume else "--out"
    if directory.exists() and not directory.is_dir():
        raise ScenarioError(f"{flag} {str(directory)!r}: is an existing file, not a directory")
    if stored.exists():
        try:
            previous = _config.from_toml_file(stored)
        except (OSError, UnicodeDecodeError, ValueError) as e:  # ScenarioError is a ValueError
            raise ScenarioError(
                f"{flag} {str(directory)!r}: unreadable config.toml ({e})"
            ) from None
        if not _config.same(previous, cfg):
            raise ScenarioError(
                f"{flag} {str(directory)!r}: holds a different configuration "
                "(see its config.toml); use another directory"
            )
        return
    if resume:
        raise ScenarioError(f"--resume {str(directory)!r}: no Monte Carlo there (no config.toml)")
    if directory.exists() and any(directory.iterdir()):
        raise ScenarioError(
            f"--out {str(directory)!r}: not empty and not a Monte Carlo output; use another one"
        )
    atomic_write_bytes(stored, cfg.to_toml().encode())


def balanced_chunk(runs: int, chunk_size: int) -> int:
    """The chunk size actually used: the smallest that keeps the number of chunks of
    ``chunk_size`` (10,000 runs in chunks of 256: 40 chunks of 250, not 39 of 256 and a 41st
    padded with 240 runs computed for nothing). Results do not depend on it."""
    return -(-runs // -(-runs // chunk_size))


def chunk_bounds(runs: int, chunk: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of every chunk of ``chunk`` runs (the last one may be shorter)."""
    return [(a, min(a + chunk, runs)) for a in range(0, runs, chunk)]


def chunk_path(directory: Path, k: int) -> Path:
    return Path(directory) / "chunks" / f"c{k:06d}.npz"


def chunks_left(directory: Path, n_chunks: int) -> int:
    """How many of chunks ``0 .. n_chunks - 1`` have no file on disk yet."""
    return sum(not chunk_path(directory, k).exists() for k in range(n_chunks))


def claim_chunk(directory: Path, k: int) -> bool:
    """Claim chunk ``k`` for this process: ``True`` when the chunk is not on disk and no other
    process has claimed it (:func:`jaxftc.cli.layout.claim`)."""
    done = chunk_path(directory, k)
    return layout.claim(done.with_suffix(".claim"), done.exists)


def clear_claims(directory: Path) -> None:
    """Remove every claim (those an interrupted run left), the record of plots another
    process wrote (:func:`plots_record`) and the mark of the compiled program
    (:func:`compiled_mark`): before the processes start."""
    for pattern in ("c*.claim", "plot-*.claim"):
        for path in (Path(directory) / "chunks").glob(pattern):
            path.unlink(missing_ok=True)
    plots_record(directory).unlink(missing_ok=True)
    compiled_mark(directory).unlink(missing_ok=True)


def compiled_mark(directory: Path) -> Path:
    """The file the first process writes once it has compiled the chunk program (and written
    it to the persistent compilation cache): the others wait for it, then load the program."""
    return Path(directory) / "chunks" / "compiled"


def mark_compiled(directory: Path) -> None:
    """Write :func:`compiled_mark`."""
    path = compiled_mark(directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch()


def claim_figure(directory: Path, name: str) -> bool:
    """Claim figure ``name`` of the plots for this process (``True`` once, to the first
    process that asks after :func:`clear_claims`)."""
    return layout.claim(Path(directory) / "chunks" / f"plot-{name}.claim", lambda: False)


def plots_record(directory: Path) -> Path:
    """Where another process lists the figures it drew from the chunks on disk (JSON: figure
    -> file name, the seconds it took), for the first process's ``run.json``."""
    return Path(directory) / "chunks" / "plots.json"


def save_chunk(directory: Path, k: int, result: ChunkResult) -> None:
    """Write chunk ``k`` atomically (readers see all of it or none of it), then drop its
    claim (after the write: a process that finds no claim finds the chunk)."""
    arrays = {"index": result.index, "status": result.status}
    arrays.update({f"draw.{n}": v for n, v in result.draws.items()})
    arrays.update({f"metric.{n}": v for n, v in result.metrics.items()})
    arrays.update({f"envelope.{n}": v for n, v in (result.envelope or {}).items()})
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(chunk_path(directory, k), buf.getvalue())
    chunk_path(directory, k).with_suffix(".claim").unlink(missing_ok=True)


def load_chunk(directory: Path, k: int, start: int, stop: int) -> ChunkResult | None:
    """Chunk ``k`` if its file is there and covers exactly ``start .. stop - 1``."""
    path = chunk_path(directory, k)
    if not path.exists():
        return None
    with np.load(path) as z:
        index = z["index"]
        if not np.array_equal(index, np.arange(start, stop)):
            return None
        env = {n[9:]: z[n] for n in z.files if n.startswith("envelope.")}
        return ChunkResult(
            index,
            {n[5:]: z[n] for n in z.files if n.startswith("draw.")},
            {n[7:]: z[n] for n in z.files if n.startswith("metric.")},
            z["status"],
            env or None,
        )


def concatenate(results: list[ChunkResult]) -> ChunkResult:
    """All chunks as one result, in run order (the envelope's recorded runs too)."""
    results = sorted(results, key=lambda r: int(r.index[0]))
    parts = [r.envelope for r in results if r.envelope is not None]
    env = None
    if parts:
        env = {n: np.concatenate([e[n] for e in parts]) for n in parts[0] if n != "time"}
        env["time"] = parts[0]["time"]
    return ChunkResult(
        np.concatenate([r.index for r in results]),
        {n: np.concatenate([r.draws[n] for r in results]) for n in results[0].draws},
        {n: np.concatenate([r.metrics[n] for r in results]) for n in results[0].metrics},
        np.concatenate([r.status for r in results]),
        env,
    )
