"""What every command line built on jaxftc shares: the parser, the scenario options, exit codes.

Used by ``jaxftc`` itself (:mod:`jaxftc.cli`) and by the tools that add subcommands to it through
the ``jaxftc.commands`` entry-point group (see :func:`tool_commands`), so that all of them read
``--config``/``--set`` the same way, print help the same way, and turn bad input into one line on
stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
from collections.abc import Callable
from importlib import metadata

from .scenario import ScenarioError

EXIT_USAGE = 2
"""Exit code of bad input: a bad option, scenario file or value (as argparse's own)."""
EXIT_INTERRUPTED = 130
COMMANDS_GROUP = "jaxftc.commands"
"""Entry-point group of the tools' subcommands: each names an ``add_parser(subparsers)``."""

_ROLE = re.compile(r":[\w:.-]+:`~?([^`<]*?)(?:\s*<[^`>]*>)?`")
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)
_INTERPRETED = re.compile(r"(?<![\w`])`([^`]+?)`(?:_)?(?![\w`])")
_EMPHASIS = re.compile(r"(?<![\w*])\*{1,2}([^\s*][^*]*?)\*{1,2}(?![\w*])")


def plain_text(rst: str) -> str:
    """A docstring's reStructuredText as plain text: roles, literals and emphasis unmarked.

    ``:mod:`~a.b``` becomes ``b``, ````x```` and ```x``` become ``x``, ``*x*`` becomes ``x``;
    the indentation common to its lines is removed (:func:`inspect.cleandoc`).
    """
    text = inspect.cleandoc(rst)
    text = _ROLE.sub(
        lambda m: m.group(1).rsplit(".", 1)[-1] if "~" in m.group(0) else m.group(1), text
    )
    text = _LITERAL.sub(r"\1", text)
    text = _INTERPRETED.sub(r"\1", text)
    return _EMPHASIS.sub(r"\1", text)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help with each option's default appended, ``(default: X)``, and paragraphs kept.

    Defaults that say nothing (``None``, ``False``, an empty list) are not shown: those options
    take their value from the scenario or the tool's configuration, and their help says so.
    """

    def _get_help_string(self, action):
        default = action.default
        if default is None or default is False or default == [] or default == ():
            return action.help
        return super()._get_help_string(action)

    def _fill_text(self, text, width, indent):
        paragraphs = re.split(r"\n\s*\n", text.strip())
        return "\n\n".join(
            super(HelpFormatter, self)._fill_text(p, width, indent) for p in paragraphs
        )


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` for jaxftc's commands.

    An error is one line on stderr and exit code :data:`EXIT_USAGE`; the description and epilog
    may be docstrings (reStructuredText, shown as plain text by :func:`plain_text`); the help
    uses :class:`HelpFormatter`. Pass it as ``parser_class`` to ``add_subparsers`` so that the
    subcommands' parsers are the same.
    """

    def __init__(self, *args, description=None, epilog=None, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(
            *args,
            description=None if description is None else plain_text(description),
            epilog=None if epilog is None else plain_text(epilog),
            **kwargs,
        )

    def error(self, message):  # one line, exit 2, like every other bad input
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def add_scenario_options(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeatable ``--set section.key=value``."""
    parser.add_argument("--config", metavar="FILE", help="scenario TOML (see `jaxftc scenario`)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one scenario value (TOML syntax; repeatable)",
    )


def load_scenario_args(args, extra_sections=()):
    """Validated ``(scenario, extras)`` from ``--config``/``--set`` (see :func:`scenario.load`)."""
    from .scenario import load

    return load(args.config, args.overrides, extra_sections)


def enable_dtype(dtype: str) -> None:
    """Turn on 64-bit JAX when the run asks for float64 (must precede any JAX computation)."""
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)


def tool_commands(warn: bool = True) -> list[Callable]:
    """The ``add_parser`` functions of the installed tools (group :data:`COMMANDS_GROUP`).

    Args:
        warn: print one line on stderr for each entry point that cannot be loaded (it is left
            out either way).
    """
    found = []
    for ep in metadata.entry_points(group=COMMANDS_GROUP):
        try:
            found.append(ep.load())
        except (ImportError, AttributeError) as e:
            if warn:
                print(f"jaxftc: warning: command {ep.name!r} unavailable ({e})", file=sys.stderr)
    return found


def tool_sections() -> tuple[str, ...]:
    """The scenario sections owned by the installed tools, in entry-point order.

    A tool declares them as the attribute ``sections`` (a tuple of names) of its ``add_parser``
    entry point; jaxftc's own commands accept and ignore these sections.
    """
    out: list[str] = []
    for add in tool_commands(warn=False):
        out += [s for s in getattr(add, "sections", ()) if s not in out]
    return tuple(out)


def run(func, args) -> int:
    """Call ``func(args)``, turning input errors (a bad value, or a plant whose output is not
    decoupled: :class:`~jaxftc.nlga.DesignError`) into one line on stderr and exit code 2."""
    from .nlga import DesignError

    try:
        return func(args)
    except (ScenarioError, DesignError) as e:
        print(f"jaxftc: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("jaxftc: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
