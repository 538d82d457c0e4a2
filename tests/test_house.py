"""The house rules of the code's layout: the library (``jaxftc`` without ``jaxftc.cli``) is a
library, and the packages import each other without cycles.

Which check covers what, and why:

- :func:`test_no_import_cycles`: every module of ``jaxftc``, ``montecarlo`` and ``tuning``, read
  as source (AST, so that nothing is imported), with its imports at module level and inside
  functions alike (a function-level import hides a cycle, it does not remove it), relative ones
  resolved, and the names that a package's ``__getattr__`` imports on first use (its
  ``_SUBMODULES`` and ``_NAMES`` tables). Any cycle fails the test and is named.
  :func:`test_the_cycle_finder_finds_cycles` and
  :func:`test_the_import_reader_sees_function_level_and_relative_imports` check the checker.
- :func:`test_no_module_imports_jax_private_modules`: the same sources, no import of ``jax._src``
  (JAX's private modules change without notice between releases);
  :func:`test_backend_started_agrees_with_jax_and_changes_nothing`: the public replacement of
  the one private query the commands needed says what JAX's private function says.
- :func:`test_library_modules_import_no_command_machinery`: the library's sources import none of
  ``argparse``, ``subprocess``, ``signal``, ``matplotlib`` or ``jaxftc.cli``, at module level or
  in a function. For ``subprocess`` this is the only check that can tell: JAX imports it, so it
  is in ``sys.modules`` after ``import jax`` whatever jaxftc does.
- :func:`test_importing_the_library_has_no_side_effects`: a fresh interpreter that looks like the
  ``jaxftc`` console script (``sys.argv[0]``) and has Python's default SIGINT handler imports
  ``jaxftc`` and every library module; SIGINT's handler is still Python's default and
  ``argparse``, ``matplotlib`` and ``jaxftc.cli`` are not in ``sys.modules``: what the library
  imports at module level, JAX's and NumPy's imports included (SciPy imports ``argparse`` and
  python-control imports ``matplotlib``, which the library therefore imports only inside the
  functions that need them).
- :func:`test_importing_the_library_keeps_matplotlib_backend`: a fresh interpreter that chose a
  matplotlib backend keeps it after importing every library module (the plots, which choose
  Agg, are the commands').
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jaxftc", "montecarlo", "tuning")
COMMAND_LAYER = "jaxftc.cli"
COMMAND_MODULES = ("argparse", "subprocess", "signal", "matplotlib", COMMAND_LAYER)


def _modules() -> dict[str, Path]:
    """Module name -> source file, for every module of :data:`PACKAGES`."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _imports(name: str) -> list[tuple[str, int]]:
    """``(imported module name, line)`` of every import in module ``name``'s source: module level,
    in functions and classes, relative ones resolved; ``from m import x`` names ``m.x`` where that
    is a module, else ``m``; a package's ``_SUBMODULES``/``_NAMES`` tables (names its
    ``__getattr__`` imports on first use) name their submodules."""
    tree = ast.parse(MODULES[name].read_text(), filename=str(MODULES[name]))
    package = name if _is_package(name) else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                out.append((sub if sub in MODULES else source, node.lineno))
        elif isinstance(node, ast.Assign) and _is_package(name):
            targets = [t.id for t in node.targets if isinstance(t, ast.Name)]
            if targets in (["_SUBMODULES"], ["_NAMES"]):
                table = ast.literal_eval(node.value)
                subs = table if targets == ["_SUBMODULES"] else [m for m, _ in table.values()]
                out += [(f"{name}.{s}", node.lineno) for s in subs]
    return out


def _graph() -> dict[str, set[str]]:
    """Module -> the modules of :data:`PACKAGES` it imports."""
    return {
        name: {target for target, _ in _imports(name) if target in MODULES and target != name}
        for name in MODULES
    }


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every elementary cycle of ``graph`` (each once, starting at its smallest module name)."""
    cycles = []
    order = sorted(graph)
    for i, start in enumerate(order):
        allowed = set(order[i:])  # cycles through an earlier module were found from it
        stack = [(start, iter(sorted(graph[start] & allowed)))]
        path, on_path = [start], {start}
        while stack:
            node, successors = stack[-1]
            for nxt in successors:
                if nxt == start:
                    cycles.append([*path, start])
                elif nxt not in on_path:
                    path.append(nxt)
                    on_path.add(nxt)
                    stack.append((nxt, iter(sorted(graph[nxt] & allowed))))
                    break
            else:
                stack.pop()
                on_path.discard(path.pop())
    return cycles


def test_the_cycle_finder_finds_cycles():
    graph = {"a": {"b"}, "b": {"c", "a"}, "c": {"a"}, "d": {"a"}}
    assert import_cycles(graph) == [["a", "b", "a"], ["a", "b", "c", "a"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_reader_sees_function_level_and_relative_imports():
    """``jaxftc.cli`` imports its ``reproduce`` module inside a function (``from .reproduce
    import main``): the reader must see it, resolved to ``jaxftc.cli.reproduce``."""
    assert "jaxftc.cli.reproduce" in _graph()["jaxftc.cli"]
    assert "jaxftc.rollout" in _graph()["jaxftc"]  # jaxftc's table of names imported on first use


def test_no_import_cycles():
    cycles = import_cycles(_graph())
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_module_imports_jax_private_modules():
    found = [
        f"{MODULES[name].relative_to(ROOT)}:{line}: {target}"
        for name in MODULES
        for target, line in _imports(name)
        if target == "jax._src" or target.startswith("jax._src.")
    ]
    assert not found, "\n".join(found)


BACKEND_STARTED = """
import json, jax
from jax._src import xla_bridge  # JAX's private query: the oracle here, not in the package
from jaxftc.cli import layout
seen = []
for step in ("fresh", "configured", "computed"):
    if step == "configured":
        jax.config.update("jax_num_cpu_devices", 1)
    if step == "computed":
        jax.numpy.ones(3).block_until_ready()
    seen.append([layout.backend_started(), xla_bridge.backends_are_initialized(),
                 jax.config.jax_num_cpu_devices])
print(json.dumps(seen))
"""


def test_backend_started_agrees_with_jax_and_changes_nothing():
    """:func:`jaxftc.cli.layout.backend_started` (public API only) says what JAX's private
    ``backends_are_initialized`` says, before and after the backend starts, and leaves the
    option it probes as it was."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    proc = subprocess.run(
        [sys.executable, "-c", BACKEND_STARTED],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout.splitlines()[-1])
    assert seen == [[False, False, -1], [False, False, 1], [True, True, 1]], seen


def _library_modules() -> list[str]:
    """``jaxftc`` and its modules, less the command layer and ``python -m``'s entry point."""
    return [
        name
        for name in MODULES
        if name.split(".")[0] == "jaxftc"
        and not (name == COMMAND_LAYER or name.startswith(COMMAND_LAYER + "."))
        and name.rpartition(".")[2] != "__main__"
    ]


def test_library_modules_import_no_command_machinery():
    modules = _library_modules()
    assert {"jaxftc", "jaxftc.rollout", "jaxftc.noise", "jaxftc.plants.base"} <= set(modules)
    found = [
        f"{MODULES[name].relative_to(ROOT)}:{line}: {target}"
        for name in modules
        for target, line in _imports(name)
        if any(target == m or target.startswith(m + ".") for m in COMMAND_MODULES)
    ]
    assert not found, "\n".join(found)


IMPORT_ALL = """
import importlib, json, signal, sys
{before}
sys.argv[0] = "/usr/local/bin/jaxftc"  # as the console script: no guessing it is a command
signal.signal(signal.SIGINT, signal.default_int_handler)
import jaxftc
for name in {modules!r}:
    importlib.import_module(name)
print(json.dumps({{
    "sigint_default": signal.getsignal(signal.SIGINT) is signal.default_int_handler,
    "loaded": sorted(m for m in {watched!r} if m in sys.modules),
    {after}
}}))
"""


def _import_all(before: str = "", after: str = "") -> dict:
    code = IMPORT_ALL.format(
        before=before,
        after=after,
        modules=_library_modules(),
        watched=["argparse", "matplotlib", COMMAND_LAYER],
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


def test_importing_the_library_has_no_side_effects():
    found = _import_all()
    assert found == {"sigint_default": True, "loaded": []}, found


def test_importing_the_library_keeps_matplotlib_backend():
    found = _import_all(
        before="import matplotlib; matplotlib.use('svg')",
        after='"backend": matplotlib.get_backend(),',
    )
    assert found["sigint_default"] and found["backend"] == "svg", found


def test_the_readme_layout_is_the_folder_tree():
    """The README's "Layout" tree names folders that exist, and every package folder of the
    repository (and every subpackage of jaxftc and tuning) is in it."""
    readme = (ROOT / "README.md").read_text()
    block = readme.split("## Layout", 1)[1].split("```text", 1)[1].split("```", 1)[0]
    listed, parents = set(), []
    for line in block.strip("\n").splitlines():
        name = line.split()[0]
        depth = (len(line) - len(line.lstrip(" "))) // 2
        parents = parents[:depth] + [name.rstrip("/")]
        listed.add("/".join(parents))
    for path in listed:
        assert (ROOT / path).is_dir(), f"README layout names {path}/, which is not a folder"
    packages = {p.parent.relative_to(ROOT).as_posix() for p in ROOT.glob("*/__init__.py")}
    packages |= {p.parent.relative_to(ROOT).as_posix() for p in ROOT.glob("jaxftc/*/__init__.py")}
    packages |= {p.parent.relative_to(ROOT).as_posix() for p in ROOT.glob("tuning/*/__init__.py")}
    missing = sorted(packages - listed)
    assert not missing, f"package folders missing from the README layout: {missing}"
