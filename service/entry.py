"""The ``shapdrive`` console script: one subcommand per stage.

Each package registers its own subcommands from its ``cli.py``. The dispatcher lives in
``service`` because the service is the end of the one-way data flow (recorder, then
analyzer, then service), the one package allowed to know all three.
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from collections.abc import Sequence

from analyzer import cli as analyzer_cli
from infra.flags import CommandParser
from recorder import cli as recorder_cli
from service import cli as service_cli

VERBOSE_HELP = "debug logging, and a failed command's traceback after its one-line error"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="shapdrive",
        description="Make a DQN driving policy explain itself: train, record, "
        "analyze (SHAP + random-forest rules), serve and view, for any highway-env DQN.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help=VERBOSE_HELP)
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", required=True, parser_class=CommandParser
    )
    recorder_cli.register(sub)
    analyzer_cli.register(sub)
    analyzer_cli.register_timelines(sub)
    analyzer_cli.register_compare(sub)
    service_cli.register(sub)
    service_cli.register_demo(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # output piped into `head`
        return 0
    except (ValueError, OSError) as e:
        if args.verbose:  # the way in: where it was raised, then the usual line
            traceback.print_exc(file=sys.stderr)
        print(f"shapdrive {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shapdrive {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
