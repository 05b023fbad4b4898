"""Offline demo store tool: export demos to one file, import an export file, on the store
folder itself (no service, no Zenoh).

    python -m lensdff.distill.tools export PATH [--data-dir DIR] [--ids a,b]
    python -m lensdff.distill.tools import PATH [--data-dir DIR]

DIR defaults to the distill service's (`--data-dir`, `LENSDFF_DATA_DIR`,
`$LENSDFF_HOME/data`: `config.py`). Export reads a store that must exist; import may start
a new one. Exit codes: 0 done; 1 a refused file, store or id (the message says which);
2 a bad flag or setting.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from lensdff.distill.config import DistillSettings
from lensdff.distill.store import DemoStore
from lensdff.shared.errors import LensdffError
from lensdff.shared.runtime import configure_logging


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lensdff.distill.tools", description="LensDFF demo store tool"
    )
    commands = parser.add_subparsers(dest="command", required=True)
    for name, text in (("export", "write demos to one file"), ("import", "read an export file")):
        command = commands.add_parser(name, help=f"{text} (on the store folder, no service)")
        command.add_argument("path", type=Path)
        command.add_argument(
            "--data-dir", type=Path, default=None, help="default: the service's [LENSDFF_DATA_DIR]"
        )
        if name == "export":
            command.add_argument(
                "--ids", default=None, help="comma-separated demo ids (default all)"
            )
    return parser


def run(args: argparse.Namespace) -> None:
    """Export or import as `args` say, printing what was done."""
    data_dir = args.data_dir or DistillSettings.from_env().data_dir
    # Export reads a store that must exist; import may start a new one.
    with DemoStore(data_dir, create=args.command == "import") as store:
        if args.command == "export":
            ids = [i.strip() for i in args.ids.split(",")] if args.ids else None
            written = store.export(args.path, ids)
            print(f"exported {len(written)} demos to {args.path}")
        else:
            read = store.import_(args.path)
            print(f"imported {len(read)} demos: {', '.join(read)}")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging("WARNING", "lensdff")
    try:
        run(args)
    except LensdffError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
