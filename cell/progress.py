"""Progress bars (tqdm) of the long commands: sweeps, dataset generation, training.

Decided once per command by the CLI (`configure`): a bar is drawn on stderr only when
stderr is a terminal and the command was not asked for --json, so it never mixes into
what a script reads. Library callers and worker processes, which never configure, draw none.
"""

from __future__ import annotations

import os
import sys

from tqdm import tqdm

_enabled = False


def configure(json_output: bool) -> None:
    global _enabled
    _enabled = sys.stderr.isatty() and not json_output


def enabled() -> bool:
    return _enabled


def bar(total: int, desc: str, unit: str = "it") -> tqdm:
    """A bar of `total` steps (a silent one when progress is off); use it as a context manager."""
    # A terminal that reports no size (a fresh pty) would hide the bar: 80 x 24 then.
    sized = not _enabled or os.get_terminal_size(sys.stderr.fileno()).columns > 0
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not _enabled,
                dynamic_ncols=sized, **({} if sized else {"ncols": 80, "nrows": 24}))
