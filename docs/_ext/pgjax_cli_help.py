"""The ``pgjax-help`` directive: a command's ``--help`` text, generated at build time.

```{pgjax-help} train
```

inserts what ``pgjax train --help`` prints (no argument: ``pgjax --help``), formatted
``WIDTH`` columns wide whatever the terminal, from the same argparse parsers that
:func:`pgjax.cli.main` runs, so the reference cannot drift from the command.
"""

from __future__ import annotations

import os

from docutils import nodes
from docutils.parsers.rst import Directive

WIDTH = 88


def help_text(command: str | None = None) -> str:
    """What ``pgjax [COMMAND] --help`` prints, ``WIDTH`` columns wide."""
    from pgjax import cli

    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)  # argparse's formatter reads the width from here
    try:
        parser, runners = cli._parsers()
        if command is not None:
            if command not in runners:
                raise ValueError(f"pgjax has no command {command!r}; it has {sorted(runners)}")
            parser = runners[command][0]
        return parser.format_help()
    finally:
        if saved is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = saved


class PgjaxHelp(Directive):
    optional_arguments = 1
    has_content = False

    def run(self):
        command = self.arguments[0] if self.arguments else None
        try:
            text = help_text(command)
        except ValueError as error:
            raise self.error(str(error)) from error
        block = nodes.literal_block(text, text)
        block["language"] = "text"
        return [block]


def setup(app):
    app.add_directive("pgjax-help", PgjaxHelp)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
