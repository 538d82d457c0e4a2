"""The documentation: the site builds with warnings as errors, every code block of README.md and
docs/**/*.md runs as a user would run it, the command-line reference is generated from the
parsers, and the repository carries no generated bulk.

Code blocks (fenced) are collected from the Markdown. A ``python`` block runs in a fresh
interpreter, a ``bash`` block in a fresh ``bash``, both with a user's environment (no conftest
settings: no x64, no JAX or XLA variables) in a scratch directory where the repository's folders
are visible (outputs land in the scratch directory). A ``console`` block is ``$ command`` lines,
each followed by its expected output, which must match. A ``toml`` block is validated as a
scenario (with its ``[montecarlo]`` table by :func:`montecarlo.from_tables`). An HTML comment
on the line before a block changes that:

- ``<!-- test: reduced ARGS -->`` inserts ``ARGS`` after the subcommand of every ``jaxftc``
  command of the block (``reduced NAME: ARGS``: of every ``jaxftc NAME``), a smaller size of
  the same command for a block too long for the suite;
- ``<!-- test: skip REASON -->``: not run, for the reason given (a listing, a command of
  minutes that its own test file runs at a small size, an install).

A block with neither a runnable language nor a skip marker fails the collection test.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

# Whole commands, subprocesses or compiles of several programs: deselected by the quick tier
# (pytest -m "not slow"); the full suite, and CI, run them.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
RUNNABLE = {"python", "bash", "console", "toml"}
FENCE = re.compile(r"^(`{3,})([\w+-]*)[^\n]*$")
MARKER = re.compile(r"^<!--\s*test:\s*(skip|reduced)\b\s*(.*?)\s*-->\s*$")
BLOCK_TIMEOUT_S = 180


@dataclasses.dataclass(frozen=True)
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    language: str
    code: str
    marker: str | None  # "skip" / "reduced" / None
    argument: str  # the skip reason or the reduced-size arguments

    @property
    def name(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}:{self.language or 'plain'}"

    def runnable(self) -> bool:
        return self.marker != "skip" and self.language in RUNNABLE


def blocks(page: Path) -> list[Block]:
    """The fenced code blocks of one Markdown page, with their markers."""
    lines = page.read_text().splitlines()
    found, i = [], 0
    while i < len(lines):
        opening = FENCE.match(lines[i])
        if not opening:
            i += 1
            continue
        fence, language = opening.group(1), opening.group(2).lower()
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith(fence))
        marker = MARKER.match(lines[i - 1]) if i > 0 else None
        found.append(
            Block(
                page,
                i + 1,
                language,
                "\n".join(lines[i + 1 : end]) + "\n",
                marker.group(1) if marker else None,
                marker.group(2) if marker else "",
            )
        )
        i = end + 1
    return found


ALL = [b for page in PAGES for b in blocks(page)]
RUN = [b for b in ALL if b.runnable()]


def user_environment(home: Path) -> dict:
    """A user's shell: the project's Python and console scripts on PATH, nothing of conftest,
    no JAX/XLA variables, a compilation cache of this test session's own."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    return {
        "PATH": path,
        "HOME": str(home),
        "LANG": "C.UTF-8",
        "MPLBACKEND": "Agg",
        "NO_MKDOCS_2_WARNING": "1",
        "JAXFTC_COMPILATION_CACHE": str(home / "xla-cache"),
    }


def scratch(tmp: Path) -> Path:
    """A working directory that sees the repository's folders (``docs/``, ``montecarlo/``, ...)
    but keeps what the blocks write (``out/``) to itself."""
    tmp.mkdir(parents=True, exist_ok=True)
    for entry in ROOT.iterdir():
        if entry.name not in {"out", ".git", ".venv", "site"} and not (tmp / entry.name).exists():
            (tmp / entry.name).symlink_to(entry)
    return tmp


def reduced(code: str, arguments: str) -> str:
    """``code`` with ``arguments`` inserted after the subcommand of each ``jaxftc`` command, or
    only of ``jaxftc NAME`` commands when ``arguments`` starts with ``NAME:``."""
    only = re.match(r"^(\w+):\s*", arguments)
    command = only.group(1) if only else r"\w+"
    arguments = arguments[only.end() :] if only else arguments
    pattern = re.compile(rf"(^|&&\s*|\|\s*)(jaxftc {command})\b", re.M)
    return pattern.sub(lambda m: f"{m.group(1)}{m.group(2)} {arguments}", code)


def console_steps(code: str) -> list[tuple[str, str]]:
    """``[(command, expected output)]`` of a console block."""
    steps: list[tuple[str, list[str]]] = []
    for line in code.splitlines():
        if line.startswith("$ "):
            steps.append((line[2:], []))
        elif steps:
            steps[-1][1].append(line)
    return [(command, "\n".join(out).strip()) for command, out in steps]


def execute(block: Block, tmp: Path) -> str | None:
    """Run one block; ``None`` when it did what the page says, else what went wrong."""
    cwd = scratch(tmp / "work")
    env = user_environment(tmp / "home")
    (tmp / "home").mkdir(exist_ok=True)

    def shell(argv):
        return subprocess.run(
            argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S
        )

    if block.language == "python":
        script = tmp / "block.py"
        script.write_text(block.code)
        result = shell([sys.executable, str(script)])
        return None if result.returncode == 0 else result.stderr[-3000:]
    if block.language == "bash":
        code = reduced(block.code, block.argument) if block.marker == "reduced" else block.code
        result = shell(["bash", "-euo", "pipefail", "-c", code])
        return None if result.returncode == 0 else f"{code}\n{result.stderr[-3000:]}"
    if block.language == "console":
        for command, expected in console_steps(block.code):
            result = shell(["bash", "-c", command])
            got = (result.stdout + result.stderr).strip()
            if got != expected:
                return f"$ {command}\nexpected:\n{expected}\ngot (exit {result.returncode}):\n{got}"
        return None
    if block.language == "toml":
        return validate_toml(block.code, tmp)
    return f"cannot run a {block.language!r} block"


def validate_toml(text: str, tmp: Path) -> str | None:
    import jaxftc

    data = tomllib.loads(text)
    path = tmp / "scenario.toml"
    path.write_text(text)
    try:
        scenario, extras = jaxftc.load_scenario(path, (), ("montecarlo", "tuning", "compare"))
        if "montecarlo" in data:
            import montecarlo

            montecarlo.from_tables(scenario, extras.get("montecarlo"))
    except jaxftc.ScenarioError as error:
        return str(error)
    return None


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Every runnable block, run two at a time (each in its own process and directory)."""
    base = tmp_path_factory.mktemp("blocks")
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        futures = {b.name: pool.submit(execute, b, base / f"b{i}") for i, b in enumerate(RUN)}
        return {name: future.result() for name, future in futures.items()}


@pytest.mark.parametrize("block", RUN, ids=lambda b: b.name)
def test_code_block_runs(block, outcomes):
    problem = outcomes[block.name]
    assert problem is None, f"{block.name}:\n{problem}"


def test_every_code_block_is_run_or_marked(capsys):
    unmarked = [b.name for b in ALL if not b.runnable() and b.marker != "skip"]
    assert not unmarked, f"blocks neither runnable nor marked '<!-- test: skip why -->': {unmarked}"
    assert all(b.argument for b in ALL if b.marker == "skip"), "a skip marker without a reason"
    skipped = [b for b in ALL if b.marker == "skip"]
    with capsys.disabled():
        print(
            f"\ndoc code blocks: {len(ALL)} in {len(PAGES)} pages; run {len(RUN)} "
            f"({sum(b.marker == 'reduced' for b in RUN)} at a reduced size), "
            f"not run {len(skipped)}:"
        )
        for b in skipped:
            print(f"  {b.name}: {b.argument}")
    assert len(RUN) >= 10


def test_markers_parse(tmp_path):
    page = "x\n<!-- test: skip a listing -->\n```text\na\n```\n\n```python\nprint(1)\n```\n"
    path = tmp_path / "page.md"
    path.write_text(page)
    found = blocks(path)
    assert [(b.language, b.marker, b.argument, b.code) for b in found] == [
        ("text", "skip", "a listing", "a\n"),
        ("python", None, "", "print(1)\n"),
    ]
    assert (
        reduced("jaxftc tune --out x\necho", "--steps 1") == "jaxftc tune --steps 1 --out x\necho"
    )
    two = "jaxftc scenario > a.toml && jaxftc simulate --config a.toml"
    assert reduced(two, "simulate: --json") == (
        "jaxftc scenario > a.toml && jaxftc simulate --json --config a.toml"
    )
    assert console_steps("$ a\nout 1\nout 2\n$ b\n") == [("a", "out 1\nout 2"), ("b", "")]


def test_the_site_builds_strict(tmp_path):
    """``mkdocs build --strict``: a warning (a broken link, a docstring griffe cannot read, a
    missing page) fails it. The generated pages are there."""
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env={**user_environment(tmp_path), "HOME": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    cli = (site / "cli" / "index.html").read_text()
    for command in ("simulate", "reproduce", "scenario", "montecarlo", "tune", "compare"):
        assert f"jaxftc {command}" in cli
    api = (site / "api" / "rollout" / "index.html").read_text()
    assert "rollout_metrics" in api and "ClosedLoop" in api


def _hook(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / "hooks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _generator():
    return _hook("cli_reference")


def test_docstrings_rest_markup_becomes_markdown():
    markdown = _hook("rest_markup").markdown
    text = "Uses :func:`~jaxftc.rollout.build` and :class:`jaxftc.Scenario`, ``x = 1``. In Python::"
    assert markdown(text) == "Uses `build` and `jaxftc.Scenario`, `x = 1`. In Python:"
    assert markdown(":mod:`the loop <jaxftc.rollout>`") == "`the loop`"


def _parsers(parser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def test_cli_reference_is_generated_from_the_parsers():
    """Every command and option of the parsers is on the page, and a changed help string changes
    the page (nothing is hand-written)."""
    from jaxftc.cli import build_parser

    reference = _generator().reference
    parser = build_parser()
    page = reference(parser)
    for p in _parsers(parser):
        assert f"`{p.prog}`" in page
        for action in p._actions:
            if action.help == argparse.SUPPRESS:  # hidden: the tools' internal options
                assert all(flag not in page for flag in action.option_strings)
                continue
            for flag in action.option_strings:
                assert f"`{flag}" in page or f", {flag}" in page, (p.prog, flag)
    simulate = next(p for p in _parsers(parser) if p.prog == "jaxftc simulate")
    out = next(a for a in simulate._actions if "--out" in a.option_strings)
    out.help = "where the run's files go, changed"
    changed = reference(parser)
    assert changed != page and "where the run's files go, changed" in changed
    assert "where the run's files go, changed" not in page


def _tracked(*paths) -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(
        ["git", "ls-files", *paths], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    return [ROOT / p for p in out if (ROOT / p).is_file()]


def test_no_generated_bulk_in_git():
    docs = _tracked("docs")
    assert not [p for p in _tracked() if p.suffix == ".npz"]
    assert not [p for p in docs if p.name == "runs.csv" or "/jobs/" in p.as_posix()]
    large = [p.name for p in docs if p.suffix == ".png" and p.stat().st_size > 200_000]
    assert not large, f"figures over 200 KB: {large}"
    assert sum(p.stat().st_size for p in docs) <= 5_000_000


HISTORY = re.compile(r"\b(this|previous|earlier|last|next) sessions?\b|\bissue[- ]?\d+", re.I)


def test_readme_is_a_users_document():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 300
    for page in PAGES:
        for number, line in enumerate(page.read_text().splitlines(), 1):
            assert not HISTORY.search(line), f"{page.relative_to(ROOT)}:{number}: {line}"
    assert "python -m pytest" in readme  # the test command .ci/run runs
    assert "python -m pytest" in (ROOT / ".ci" / "run").read_text()
