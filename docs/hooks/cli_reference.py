"""MkDocs hook: the command-line reference page, generated from the argparse parsers.

At every build, ``cli.md`` is written from :func:`jaxftc.cli.build_parser` (the ``jaxftc``
command with every subcommand, those of the tools included), so the page says what ``--help``
says and cannot drift from it. :func:`reference` is the generator; the hook only adds its text
to the site as a page.
"""

from __future__ import annotations

import argparse
import html
import re

PAGE = "cli.md"
"""The generated page's path in the site (the navigation names it)."""

INTRO = """\
Every command is `jaxftc <command>` (the tools' descriptions name their `python -m` form too).
Every option below is what the command's `--help` prints: this page is generated from the same
parsers at every build of the documentation. The scenario options
`--config FILE` and `--set section.key=value` take a scenario TOML and TOML values; `jaxftc
scenario --plant NAME` prints a plant's complete default scenario with a comment per key. Exit
codes are on the [errors page](errors.md).
"""


def _markdown_text(text: str) -> str:
    """Help or description text as Markdown that renders as written."""
    text = html.escape(text, quote=False)
    return re.sub(r"([\\`*_\[\]|#])", r"\\\1", text)


def _default(action: argparse.Action) -> str:
    """The default as ``--help`` shows it (nothing for defaults that say nothing)."""
    default = action.default
    if default is None or default is False or default == [] or default == ():
        return ""
    if default is argparse.SUPPRESS or isinstance(action, argparse._HelpAction):
        return ""
    return f"`{default}`"


def _help(action: argparse.Action) -> str:
    text = action.help or ""
    if "%" in text:
        text = text % {**vars(action), "prog": ""}
    if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
        text = f"{text} (one of: {', '.join(map(str, action.choices))})".lstrip()
    return _markdown_text(" ".join(text.split()))


def _options_table(parser: argparse.ArgumentParser) -> list[str]:
    rows = ["| option | default | meaning |", "| --- | --- | --- |"]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) or action.help == argparse.SUPPRESS:
            continue
        if action.option_strings:
            names = ", ".join(action.option_strings)
            if action.nargs != 0:
                names += f" {action.metavar or action.dest.upper()}"
        else:
            names = action.metavar or action.dest
        rows.append(f"| `{names}` | {_default(action)} | {_help(action)} |")
    return rows if len(rows) > 2 else []


def _subcommands(parser: argparse.ArgumentParser):
    """``(name, help, subparser)`` for each subcommand of ``parser``, in order."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, helps.get(name), sub


def _section(parser: argparse.ArgumentParser, summary: str | None, level: int) -> list[str]:
    lines = [f"{'#' * level} `{parser.prog}`", ""]
    if summary:
        lines += [_markdown_text(summary[0].upper() + summary[1:]) + ".", ""]
    lines += ["```text", parser.format_usage().strip(), "```", ""]
    if parser.description:
        for paragraph in re.split(r"\n\s*\n", parser.description.strip()):
            lines += [_markdown_text(" ".join(paragraph.split())), ""]
    table = _options_table(parser)
    if table:
        lines += [*table, ""]
    if parser.epilog:
        lines += [_markdown_text(" ".join(parser.epilog.split())), ""]
    for _name, help_text, sub in _subcommands(parser):
        lines += _section(sub, help_text, level + 1)
    return lines


def reference(parser: argparse.ArgumentParser) -> str:
    """The command-line reference of ``parser`` and all its subcommands, as Markdown.

    Args:
        parser: the top-level parser (``jaxftc.cli.build_parser()``).

    Returns:
        One page: the introduction, then per command a heading, its one-line summary, its usage,
        its description and a table of its options (flags, default, help), subcommands nested.
    """
    commands = ", ".join(f"`{name}`" for name, _, _ in _subcommands(parser))
    lines = ["# Command line", "", INTRO, f"Commands: {commands}.", ""]
    lines += _section(parser, None, 2)
    return "\n".join(lines).rstrip() + "\n"


def on_files(files, config):
    """Add the generated page (MkDocs hook event)."""
    from mkdocs.structure.files import File

    from jaxftc.cli import build_parser

    files.append(File.generated(config, PAGE, content=reference(build_parser())))
    return files
