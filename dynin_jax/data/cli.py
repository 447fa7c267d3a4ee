"""One-line errors for the data CLIs (convert, mcap_shards verify, rotation report), as evaluate.py:
`prog: error: message` on stderr and exit status 2. Bad input gets this; bugs keep their traceback."""

from __future__ import annotations

import argparse
from typing import NoReturn


def fail(parser: argparse.ArgumentParser, message: object) -> NoReturn:
    """Exit 2 with one line naming the fault (no usage block: the message says what to change)."""
    text = str(message).replace("\n", " ")
    parser.exit(2, f"{parser.prog}: error: {text}\n")
