"""Run a comparison into a directory: tune each estimator, evaluate all on the same runs.

Per plant, every estimator's gains are tuned by :func:`tuning.tune` with the same optimiser
(Adam in log space, ``tune_steps`` steps, cosine schedule), the same objective (default: the
mean square error of the friction estimate the compensator applies, ``compensator_estimate``;
``compare.objective``), the same
training runs (``batch`` runs of the ``[montecarlo]`` distribution, root seed ``seed``) and the
same box (``[default / bound_factor, default * bound_factor]``). Then one held-out
:func:`montecarlo.run` (``runs`` runs, root seed ``seed + 1``) evaluates every estimator, at
its defaults and again tuned, with every compensator on each sampled scenario and noise
realisation (common random numbers).

Layout of ``DIR``::

    compare.toml                    the resolved comparison (identity: a rerun resumes)
    <plant>/scenario.toml           the plant's base scenario (estimator gains explicit)
    <plant>/tune/<estimator>/       jaxftc tune's output (tuned.json, tuned.toml, loss curve)
    <plant>/default/, <plant>/tuned/  jaxftc montecarlo's output (runs.csv, summary.json, ...)
    leaderboard.md/.json/.csv, *.png, run.json   written when every job is done
    jobs/<job>.json                 how long each job took, and which process computed it
    claims/<job>.claim              while a process computes the job (its pid; the folder
                                    is removed when the comparison is done)

The jobs (a tuning; a Monte Carlo, which waits for its plant's tunings) are shared by the
processes of the layout (:mod:`jaxftc.cli.layout`; :func:`work`): each claims whole jobs through
``claims/`` and the first one writes the leaderboard. A job's result depends on its inputs
only, and every process runs the same one-device programs, so the layout changes no result.

A job whose output is complete is not recomputed: after an interruption, the same command
(or ``--resume DIR``) continues where it stopped, and says from where: a tuning resumes from
its saved steps (replayed, so that it ends as the uninterrupted one), a Monte Carlo from its
saved chunks.
"""

from __future__ import annotations

import json
import os
import sys
import time
import tomllib
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax

import jaxftc
from jaxftc import ScenarioError, estimators, names
from jaxftc.cli import layout
from jaxftc.cli.provenance import atomic_write_bytes, record, write_json
from jaxftc.scenario import toml_value

from .config import CompareConfig


def tuned_gains(kind: str, scenario: jaxftc.Scenario) -> tuple[str, ...]:
    """The scenario names of ``kind``'s gains that the comparison tunes.

    Every gain of the estimator marked :attr:`~jaxftc.estimators.Gain.tuned` that is positive
    in ``scenario``: a zero gain (``kalman.output_intensity``) stays as it is (a log-space tuner
    cannot move a zero); of the NLGA filter ``beta`` and ``lambda``, of the Kalman filter only
    ``friction_intensity`` (its steady gain depends on ``q_f / r`` alone).
    """
    estimator = estimators.get(kind)
    gains = []
    for g in estimator.gains:
        key = estimator.gain_key(g.name)
        if g.scenario and g.tuned and not g.real and names.value(scenario, key) > 0:
            gains.append(key)
    return tuple(gains)


def base_scenario(scenario: jaxftc.Scenario) -> jaxftc.Scenario:
    """``scenario`` with every value an estimator's tuning could move made explicit: the
    model-based compensator's coefficients and bandwidth (which otherwise follow the plant's
    friction and ``filter.bandwidth``) and the rival estimators' derived gains."""
    overrides: dict[str, Any] = {}
    for kind in estimators.kinds():
        e = estimators.get(kind)
        for g in e.gains:
            key = e.gain_key(g.name)
            if g.scenario and not g.real and names.raw(scenario, key) is None:  # follows, derived
                overrides[key] = names.value(scenario, key)
    return scenario.with_overrides(overrides)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def claim(directory: Path, cfg: CompareConfig, tables: dict, resume: bool) -> bool:
    """Make ``directory`` the home of this comparison or refuse (never overwrite).

    Returns:
        Whether ``directory`` held this comparison already (what is done there is kept).
    """
    stored = directory / "compare.toml"
    text = identity_toml(cfg, tables)
    flag = "--resume" if resume else "--out"
    if directory.exists() and not directory.is_dir():
        raise ScenarioError(f"{flag} {str(directory)!r}: is an existing file, not a directory")
    if stored.exists():
        try:
            same = tomllib.loads(stored.read_text()) == tomllib.loads(text)
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ScenarioError(
                f"{flag} {str(directory)!r}: unreadable compare.toml ({e})"
            ) from None
        if not same:
            raise ScenarioError(
                f"{flag} {str(directory)!r}: holds a different comparison (see its "
                "compare.toml); use another directory"
            )
        return True
    if resume:
        raise ScenarioError(f"--resume {str(directory)!r}: no comparison there (no compare.toml)")
    if directory.exists() and any(directory.iterdir()):
        raise ScenarioError(
            f"--out {str(directory)!r}: not empty and not a comparison; use another one"
        )
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(stored, text.encode())
    return False


def identity_toml(cfg: CompareConfig, tables: dict) -> str:
    """The comparison's settings and the tables it was given, as TOML."""
    lines = ["[compare]"]
    for key, value in cfg.to_dict().items():
        if isinstance(value, dict):
            inner = ", ".join(f"{toml_value(k)} = {toml_value(v)}" for k, v in value.items())
            lines.append(f"{key} = {{ {inner} }}")
        else:
            lines.append(f"{key} = {toml_value(value)}")
    lines.append("")
    lines.append(
        f"# the scenario and tool tables given (JSON): {json.dumps(tables, sort_keys=True)}"
    )
    return "\n".join(lines) + "\n"


def tuning_status(report: dict) -> dict[str, Any]:
    """How a tuning (its ``tuned.json``) stopped: ``converged``, ``reason``, ``steps_taken``
    and the budget ``steps``."""
    o = report["optimisation"]
    return {
        "converged": bool(o["converged"]),
        "reason": o["reason"],
        "steps_taken": int(o["steps_taken"]),
        "steps": int(report["settings"]["steps"]),
    }


def not_converged(status: dict[str, Any]) -> str | None:
    """``None`` for a converged tuning, else what stopped it, in words."""
    if status["converged"]:
        return None
    if status["steps_taken"] >= status["steps"]:
        return f"not converged (stopped at the {status['steps']}-step budget)"
    return f"not converged ({status['reason']})"


VARIANTS = ("default", "tuned")
"""The held-out Monte Carlos of each plant: every estimator at its defaults, then tuned."""


class Job(NamedTuple):
    """One piece of a comparison: tune ``what`` (an estimator) or run the Monte Carlo of
    ``what`` (a variant of :data:`VARIANTS`) on ``plant``."""

    plant: str
    stage: str  # "tune" or "montecarlo"
    what: str

    @property
    def name(self) -> str:
        return f"{self.plant}.{self.stage}.{self.what}"


def jobs(cfg: CompareConfig) -> list[Job]:
    """Every job, in the order the processes take them: a plant's Monte Carlos (which need all
    of its tunings) after the next plant's tunings, so that they are rarely waited for."""
    tune = {p: [Job(p, "tune", k) for k in cfg.estimators] for p in cfg.plants}
    mc = {p: [Job(p, "montecarlo", v) for v in VARIANTS] for p in cfg.plants}
    order: list[Job] = []
    for i, plant in enumerate(cfg.plants):
        order += tune[plant]
        if i:
            order += mc[cfg.plants[i - 1]]
    return order + mc[cfg.plants[-1]]


class _Comparison:
    """The jobs of one comparison in ``directory``: which are done (on disk), running them,
    and claiming them (a claim file per job, created atomically, holding the claimer's pid)
    when several processes share them."""

    def __init__(self, cfg, scenarios, montecarlo_table, directory: Path, process: int, check=None):
        import montecarlo

        self.cfg, self.directory, self.process = cfg, directory, process
        # Called at the jobs' safe points (after each tuning step and Monte Carlo chunk).
        self.check = check
        self.table = montecarlo_table
        self.jobs = jobs(cfg)
        self._done: set[Job] = set()
        self.base, self.dist = {}, {}
        for plant in cfg.plants:
            mc_scenario, self.dist[plant] = montecarlo.monte_carlo_scenario(
                scenarios[plant], montecarlo_table.get(plant)
            )
            self.base[plant] = base_scenario(mc_scenario)

    def output(self, job: Job) -> Path:
        return (
            self.directory / job.plant / job.stage / job.what
            if job.stage == "tune"
            else (self.directory / job.plant / job.what)
        )

    def report(self, job: Job) -> dict | None:
        """A tuning job's ``tuned.json`` (``None`` while not written); raises the tuning's
        :class:`tuning.TuningFailed` where it failed at the starting values."""
        path = self.output(job) / "tuned.json"
        if not path.exists():
            return None
        report = json.loads(path.read_text())
        if report.get("tuned") is None and report.get("failure"):
            from tuning import TuningFailed

            raise TuningFailed(report["failure"])
        return report

    def done(self, job: Job) -> bool:
        if job in self._done:
            return True
        if job.stage == "tune":
            finished = self.report(job) is not None
        else:
            out = self.output(job)
            finished = (out / "summary.json").exists() and (out / "runs.csv").exists()
        if finished:
            self._done.add(job)  # a finished job's outputs are not removed
        return finished

    def begun(self, job: Job) -> bool:
        """Not done, but partly on disk: a tuning's saved steps (``checkpoint.json``), a Monte
        Carlo's chunks (``config.toml`` and ``chunks/``), from which the job continues."""
        if self.done(job):
            return False
        out = self.output(job)
        return (out / ("checkpoint.json" if job.stage == "tune" else "config.toml")).exists()

    def blocked(self, job: Job) -> bool:
        """A Monte Carlo whose plant has a tuning not done yet."""
        return job.stage == "montecarlo" and not all(
            self.done(Job(job.plant, "tune", k)) for k in self.cfg.estimators
        )

    # Claims: DIR/claims/<job>.claim (jaxftc.cli.layout.claim), removed when the job is done;
    # records: DIR/jobs/<job>.json, written when it is done.
    def _claim_path(self, job: Job) -> Path:
        return self.directory / "claims" / f"{job.name}.claim"

    def _record_path(self, job: Job) -> Path:
        return self.directory / "jobs" / f"{job.name}.json"

    def claim(self, job: Job) -> bool:
        return layout.claim(self._claim_path(job), lambda: self.done(job))

    def held_elsewhere(self, job: Job) -> bool:
        """Whether another live process holds ``job``'s claim."""
        return layout.held_elsewhere(self._claim_path(job))

    def finishing(self, job: Job) -> bool:
        """Done, but another process is still recording it (``jobs/``, then its claim)."""
        return not self._record_path(job).exists() and self.held_elsewhere(job)

    def clear_claims(self) -> None:
        for path in (self.directory / "claims").glob("*.claim"):
            path.unlink(missing_ok=True)

    def run(self, job: Job) -> None:
        """Compute ``job`` and record how long it took (``DIR/jobs/<job>.json``)."""
        t0 = time.perf_counter()
        if job.stage == "tune":
            self._tune(job)
        else:
            self._montecarlo(job)
        write_json(
            self._record_path(job),
            {"seconds": time.perf_counter() - t0, "process": self.process, "pid": os.getpid()},
        )
        self._claim_path(job).unlink(missing_ok=True)

    def _tune(self, job: Job) -> None:
        import tuning

        cfg, base = self.cfg, self.base[job.plant]
        config = tuning.TuningConfig(
            params=tuned_gains(job.what, base),
            objective=cfg.objective,
            steps=cfg.tune_steps,
            batch=cfg.batch,
            heldout_batch=cfg.batch,
            seed=cfg.seed,
            heldout_seed=cfg.heldout_seed,
            learning_rate=cfg.learning_rate,
            bound_factor=cfg.bound_factor,
            grid=0,
        )
        scenario = base.with_overrides({"compensator.kind": job.what})
        out = self.output(job)
        tuning.tune(
            scenario,
            config,
            self.dist[job.plant],
            out,
            log=None,
            record=record(scenario, seed=cfg.seed),
            # The steps an interrupted tuning saved are replayed, not recomputed: the result
            # is the uninterrupted one's (tuning.tune's checkpoint).
            resume=(out / "checkpoint.json").exists(),
            check_interrupt=self.check,
        )

    def tuned(self, plant: str) -> dict[str, dict[str, float]]:
        """Each estimator's tuned gains on ``plant`` (its tunings must be done)."""
        return {k: self.report(Job(plant, "tune", k))["tuned"] for k in self.cfg.estimators}

    def _montecarlo(self, job: Job) -> None:
        import montecarlo

        base = self.base[job.plant]
        if job.what == "tuned":
            overrides = {k: v for g in self.tuned(job.plant).values() for k, v in g.items()}
            scenario = base.with_overrides(overrides)
        else:
            scenario = base
        table = dict(self.table.get(job.plant) or {})
        table.update(
            runs=self.cfg.runs,
            seed=self.cfg.heldout_seed,
            compensators=list(self.cfg.kinds),
            envelope_runs=0,
        )
        mc = montecarlo.from_tables(scenario, table)
        mdir = self.output(job)
        montecarlo.run(
            mc,
            mdir,
            resume=(mdir / "config.toml").exists(),
            progress=False,
            check_interrupt=self.check,
        )

    def records(self) -> dict[Job, dict]:
        """The record (time, process) of every job that has one."""
        paths = {job: self._record_path(job) for job in self.jobs}
        return {job: json.loads(p.read_text()) for job, p in paths.items() if p.exists()}

    def line(self, job: Job) -> str:
        """What a finished job found, in one line."""
        took = self._record_path(job)
        tail = ""
        if took.exists():
            t = json.loads(took.read_text())
            who = f", process {t['process']}" if t.get("process") else ""
            tail = f" [{t['seconds']:.0f} s{who}]"
        if job.stage == "tune":
            report = self.report(job)
            h = report["evaluation"]["heldout_exact"]
            gains = ", ".join(f"{k.split('.', 1)[1]} = {v:.4g}" for k, v in report["tuned"].items())
            runs = report["settings"]["heldout_batch"]
            stopped = not_converged(tuning_status(report))
            return (
                f"{job.plant}: {job.what} tuned {gains}; its objective on {runs} held-out runs "
                f"{h['initial']['objective']:.4g} at the default gains -> "
                f"{h['tuned']['objective']:.4g} tuned" + (f"; {stopped}" if stopped else "") + tail
            )
        return f"{job.plant}: Monte Carlo of {self.cfg.runs} runs, {job.what} gains{tail}"


def work(
    cfg: CompareConfig,
    scenarios: dict[str, jaxftc.Scenario],
    montecarlo_table: dict[str, dict],
    directory: str | Path,
    process: int,
    check: Callable[[], None] | None = None,
) -> int:
    """Compute jobs of the comparison in ``directory`` that no other process has claimed (one
    of the processes :func:`compare` shares them with), until none is left that this one can
    take: a Monte Carlo whose tunings another live process still computes is waited for.

    Returns:
        How many jobs this process computed.
    """
    job_set = _Comparison(cfg, scenarios, montecarlo_table, Path(directory), process, check)
    check = check or (lambda: None)
    computed = 0
    while True:
        took, waiting = False, False
        for job in job_set.jobs:
            if job_set.done(job):
                continue
            if job_set.blocked(job):
                waiting |= any(
                    job_set.held_elsewhere(Job(job.plant, "tune", k)) for k in cfg.estimators
                )
                continue
            if not job_set.claim(job):
                continue
            job_set.run(job)
            computed += 1
            took = True
            check()
        if not took and not waiting:
            return computed
        if not took:
            time.sleep(0.2)
            check()


def compare(
    cfg: CompareConfig,
    scenarios: dict[str, jaxftc.Scenario],
    montecarlo_table: dict[str, dict],
    directory: str | Path,
    resume: bool = False,
    log: Callable[[str], None] | None = _stderr,
    progress: bool = True,
    tables: dict | None = None,
    processes: int = 1,
    start_others: Callable[[int], Any] | None = None,
    check_interrupt: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Tune and evaluate every estimator on every plant; write the leaderboard.

    Args:
        cfg: validated settings.
        scenarios: plant name -> its scenario (validated).
        montecarlo_table: plant name -> its raw ``[montecarlo]`` table (distribution and run
            settings; ``runs``, ``seed`` and ``compensators`` are set here).
        directory: output directory (see the module docstring).
        resume: the directory must hold this comparison already.
        log: one line per finished job (``None``: silent).
        progress: a progress bar over the jobs on stderr.
        tables: the raw tables given (recorded in ``compare.toml`` as the identity).
        processes: how many local processes may share the jobs (no more than jobs left).
        start_others: ``start_others(n)`` starts processes ``1 .. n - 1`` (each running
            :func:`work`), once this directory holds the comparison; returns an object with
            ``running()``, ``stop()`` and ``failures()``
            (:class:`jaxftc.cli.layout.LocalProcesses`). Without it the jobs run here.
        check_interrupt: called where stopping is safe (after each tuning step, Monte Carlo
            chunk and job, while waiting for the others, between the outputs): it raises
            (``KeyboardInterrupt``) to stop, with what is finished on disk
            (:class:`jaxftc.cli.commandline.SafeInterrupts`).

    Returns:
        The leaderboard (as in ``leaderboard.json``).
    """
    from tuning.parameters import scenario_value

    from . import leaderboard

    say = log or (lambda _: None)
    check = check_interrupt or (lambda: None)
    directory = Path(directory)
    existed = claim(directory, cfg, tables or {}, resume)
    t_start = time.perf_counter()
    job_set = _Comparison(cfg, scenarios, montecarlo_table, directory, 0, check_interrupt)
    for plant in cfg.plants:
        pdir = directory / plant
        pdir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(pdir / "scenario.toml", job_set.base[plant].to_toml().encode())
    job_set.clear_claims()  # those an interrupted comparison left
    left = sum(not job_set.done(j) for j in job_set.jobs)
    if existed:
        say(resuming_text(job_set, directory))
    processes = max(min(processes, left), 1) if start_others is not None else 1
    others = start_others(processes) if processes > 1 else None
    layout_line = layout.layout_text(processes, len(jax.devices()))
    bar = None
    if progress:
        from tqdm import tqdm

        say(f"compare: {len(job_set.jobs)} jobs, {layout_line} -> {directory}")
        bar = tqdm(total=len(job_set.jobs), unit="job", file=sys.stderr)
    announced: set[Job] = set()

    def announce() -> None:  # a line per job newly found done, by whichever process
        for job in job_set.jobs:
            if job not in announced and job_set.done(job):
                if job_set.finishing(job):
                    continue  # its time is not recorded yet: say it at the next look
                announced.add(job)
                if bar is not None:
                    bar.update(1)
                say(job_set.line(job))

    announce()
    try:
        while True:
            took = False
            for job in job_set.jobs:
                if job_set.done(job) or job_set.blocked(job):
                    continue
                if others is not None and not job_set.claim(job):
                    continue
                if bar is not None:
                    doing = "tune" if job.stage == "tune" else "Monte Carlo,"
                    bar.set_description_str(f"{job.plant}: {doing} {job.what}")
                job_set.run(job)
                took = True
                announce()
                check()
            announce()
            if len(announced) == len(job_set.jobs):
                break
            if others is not None and others.running():
                if not took:
                    time.sleep(0.2)
                    check()
                continue
            # Nobody else computes: what is left was claimed by a process that stopped
            # (its claim stays) or waits on such a job; compute it here.
            if others is not None:
                for line in others.failures():
                    _stderr(f"compare: warning: {line} (its jobs were computed here)")
                others = None
            elif not took:  # pragma: no cover - every job runs in order in one process
                raise RuntimeError("compare: jobs left that this process cannot run")
            job_set.clear_claims()
    except BaseException:
        if others is not None:
            others.stop()
        raise
    finally:
        if bar is not None:
            bar.close()
    if others is not None:
        for line in others.failures():
            _stderr(f"compare: warning: {line} (the others computed its jobs)")
    results: dict[str, Any] = {}
    for plant in cfg.plants:
        base = job_set.base[plant]
        results[plant] = {
            "tuned_gains": job_set.tuned(plant),
            "tuning": {
                k: tuning_status(job_set.report(Job(plant, "tune", k))) for k in cfg.estimators
            },
            "default_gains": {
                kind: {name: scenario_value(base, name) for name in tuned_gains(kind, base)}
                for kind in cfg.estimators
            },
        }
        for variant in VARIANTS:
            mdir = directory / plant / variant
            results[plant][variant] = json.loads((mdir / "summary.json").read_text())
    say("writing the leaderboard and plots")
    board = leaderboard.build(cfg, directory, results)
    records = job_set.records()
    computed_by = Counter(str(r.get("process", 0)) for r in records.values())
    board["record"] = record(
        scenarios[cfg.plants[0]],
        seed=cfg.seed,
        compare=cfg.to_dict(),
        wall_s=time.perf_counter() - t_start,
        layout=layout_line,
        processes=processes,
        jobs_computed_by_process=dict(computed_by),
    )
    board["timing_s"] = {job.name: r["seconds"] for job, r in records.items()}
    check()
    leaderboard.write(directory, board)
    check()
    leaderboard.plots(cfg, directory, board, scenarios)
    write_json(directory / "run.json", board["record"])
    # Every job is done and its claim removed (by the outputs' time the others have ended).
    _remove_if_empty(directory / "claims")
    return board


def resuming_text(job_set: _Comparison, directory: Path) -> str:
    """What a rerun finds in ``directory``: how many jobs are done, and begun."""
    total = len(job_set.jobs)
    done = sum(job_set.done(j) for j in job_set.jobs)
    begun = [j for j in job_set.jobs if job_set.begun(j)]
    text = f"compare: resuming {directory}: {done} of {total} jobs done"
    if begun:
        what = ", ".join(
            f"{j.plant} {'tuning of ' + j.what if j.stage == 'tune' else j.what + ' Monte Carlo'}"
            for j in begun
        )
        text += f"; continuing from their saved steps and chunks: {what}"
    return text


def _remove_if_empty(path: Path) -> None:
    try:
        path.rmdir()
    except OSError:  # absent, or not empty
        pass
