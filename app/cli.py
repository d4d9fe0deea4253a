"""The ``clear-study`` console script: one entry point, one module per subcommand.

Errors a user can fix (bad arguments, bad files, ``ValueError`` from the pipeline)
are printed as one line on stderr with exit code 2; nothing prints a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from typing import NoReturn

#: subcommand -> module under app.commands. Only modules that exist are offered.
COMMANDS: dict[str, str] = {
    "serve": "serve",
    "render": "render",
    "hit-xml": "hit_xml",
    "simulate": "simulate",
    "reproduce": "reproduce",
    "benchmark-filters": "benchmark_filters",
    "pretrain": "pretrain",
    "replay": "replay",
    "simulate-crowd": "simulate_crowd",
    "prolific": "prolific",
    "teach-replay": "teach_replay",
    "teach-report": "teach_report",
    "compare-replay": "compare_replay",
    "compare-report": "compare_report",
    "docs": "docs",
}


class UsageError(Exception):
    """A problem with the user's input; shown as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line instead of usage + error
        raise UsageError(f"{self.prog}: {message}")


def _available() -> dict[str, str]:
    return {
        name: mod
        for name, mod in COMMANDS.items()
        if importlib.util.find_spec(f"app.commands.{mod}") is not None
    }


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser; with ``only``, import just that subcommand's module."""
    parser = _Parser(prog="clear-study", description="CLEAR Study: crowdsourced feedback studies and the CLEAR filter.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, mod in _available().items():
        if only is not None and name != only:
            sub.add_parser(name, add_help=False)
            continue
        module = importlib.import_module(f"app.commands.{mod}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    first = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(only=first if first in COMMANDS else None)
        if not argv or first is None and not any(a in ("-h", "--help") for a in argv):
            parser.print_help(sys.stderr)
            return 2
        args = parser.parse_args(argv)
        if not hasattr(args, "_run"):
            raise UsageError(f"clear-study: unknown command {first!r}")
        return int(args._run(args) or 0)
    except SystemExit as e:  # --help exits 0; keep argparse's own codes
        return int(e.code or 0)
    except KeyboardInterrupt:
        print("clear-study: interrupted", file=sys.stderr)
        return 130
    except (UsageError, ValueError, OSError) as e:
        print(_one_line(e), file=sys.stderr)
        return 2
    except Exception as e:  # last resort: never a traceback
        print(f"clear-study: internal error: {type(e).__name__}: {_one_line(e)}", file=sys.stderr)
        return 1


def _one_line(e: BaseException) -> str:
    text = str(e) or type(e).__name__
    return " ".join(text.split())


if __name__ == "__main__":
    raise SystemExit(main())
