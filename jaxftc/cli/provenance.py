"""What produced an output: the record written next to it (command, versions, machine,
scenario, seed), and atomic file writing."""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from .interrupts import python_module

PACKAGES = (
    "jaxftc",
    "jax",
    "jaxlib",
    "ml_dtypes",
    "numpy",
    "optax",
    "control",
    "matplotlib",
    "scipy",
    "tqdm",
)


def versions() -> dict[str, str]:
    """Installed versions of jaxftc, Python and the numerical stack."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def cpuinfo_field(name: str) -> str | None:
    """The value of the first ``name`` line of ``/proc/cpuinfo`` (``None`` where there is none
    or the file cannot be read)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(name):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def _cpu_model() -> str:
    return cpuinfo_field("model name") or platform.processor() or "unknown"


def machine() -> dict[str, Any]:
    """Host description: OS, CPU model, logical cores, JAX devices, the ``XLA_FLAGS`` the
    programs were compiled under (they can change float32 rounding)."""
    import jax

    return {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def command_line() -> str:
    """This process's command line as it is typed, shell-quoted: ``jaxftc compare --out o``,
    not the console script's installed path; ``python -m montecarlo --runs 8`` for a module
    run (:func:`~jaxftc.cli.interrupts.python_module`); a script by the name it was given
    (``python docs/examples/own_plant.py``)."""
    if not sys.argv:
        return ""
    args = [shlex.quote(a) for a in sys.argv[1:]]
    module = python_module()
    if module is not None:
        return " ".join(["python", "-m", shlex.quote(module), *args])
    program = sys.argv[0]
    if program.endswith(".py") or program in ("-c", "-"):
        return " ".join(["python", shlex.quote(program), *args])
    return " ".join([shlex.quote(os.path.basename(program)), *args])  # a console script


def record(scenario=None, seed=None, **extra) -> dict[str, Any]:
    """The record written next to every output.

    Args:
        scenario: the :class:`~jaxftc.scenario.Scenario` run, stored as ``scenario`` (its
            ``to_dict()``) when given.
        seed: the root seed, stored as ``seed`` when given.
        **extra: further entries, added last (they replace any of the above).

    Returns:
        ``{"command", "created", "versions", "machine"}``, then ``scenario``, ``seed`` and
        ``extra``: the command line as typed (:func:`command_line`), the local time,
        :func:`versions`, :func:`machine`.
    """
    out = {
        "command": command_line(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": versions(),
        "machine": machine(),
    }
    if scenario is not None:
        out["scenario"] = scenario.to_dict()
    if seed is not None:
        out["seed"] = seed
    out.update(extra)
    return out


def to_jsonable(value: Any) -> Any:
    """Convert NumPy/JAX scalars and arrays, tuples and NaN/inf into JSON-safe values."""
    import numpy as np

    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if hasattr(value, "__array__") and not isinstance(value, (str, bytes)):
        arr = np.asarray(value)
        return to_jsonable(arr.item()) if arr.ndim == 0 else to_jsonable(arr.tolist())
    if isinstance(value, float) and (value != value or value in (float("inf"), float("-inf"))):
        return None if value != value else ("inf" if value > 0 else "-inf")
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    return str(value)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write a file so that readers see the old content or the new, never half of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; give it a normal file's mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON (NaN -> null)."""
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n"
    atomic_write_bytes(path, text.encode())
