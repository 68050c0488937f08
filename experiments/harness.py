"""The command line of a research harness: ``python -m experiments.<name> [options]``, with
the product's logging and error handling (an ``MPFError`` is one line on stderr, exit 2)."""
from __future__ import annotations

import argparse
import logging
import sys
from typing import Callable

from mpf_ros.core.errors import MPFError


def parser(name: str, add_arguments: Callable, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f'python -m experiments.{name}', description=description)
    p.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    add_arguments(p)
    return p


def run(name: str, add_arguments: Callable, main: Callable, description: str,
        argv: list[str] | None = None) -> int:
    args = parser(name, add_arguments, description).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format='%(levelname)s %(name)s: %(message)s')
    try:
        return int(main(args) or 0)
    except MPFError as err:
        print(f'error: {err}', file=sys.stderr)
        return 2
