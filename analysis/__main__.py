"""``python -m analysis summary | report | observations | power`` (docs/analysis.md)."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Any

from analysis import summary as summary_mod
from analysis.summary import StoreReadError, SummaryError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m analysis", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--plugins",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="plug-in modules to import first (their metrics join the summary and the report)",
    )
    common.add_argument(
        "--wait-s",
        type=_seconds,
        default=120.0,
        help="the longest any wait on the MLflow store may take, retries included (default 120)",
    )

    s = commands.add_parser(
        "summary", parents=[common], help="MLflow -> one row per scenario and planner (CSV)"
    )
    s.add_argument("--tracking-uri", help="default: MLFLOW_TRACKING_URI, else ./mlflow.db")
    s.add_argument("--experiment", default="vlmplan")
    s.add_argument("--out", required=True, type=Path, help="the summary CSV to write")

    r = commands.add_parser(
        "report", parents=[common], help="tables, figures and observations from a summary"
    )
    r.add_argument("--summary", required=True, type=Path)
    r.add_argument("--out", required=True, type=Path, help="directory for the report")
    r.add_argument("--holm", action="store_true", help="Holm-correct across scenarios")
    r.add_argument(
        "--tracking-uri", help="the store the summary came from (scene figure); default as summary"
    )
    r.add_argument("--experiment", default="vlmplan")
    r.add_argument(
        "--mlflow-ui", default="http://127.0.0.1:5000", help="where index.html links the runs"
    )

    g = commands.add_parser(
        "guide",
        parents=[common],
        help="what to open after a sweep: the UI, the report, a storyboard",
    )
    g.add_argument("--tracking-uri", help="default: MLFLOW_TRACKING_URI, else ./mlflow.db")
    g.add_argument("--experiment", default="vlmplan")
    g.add_argument("--report", type=Path, default=Path("reports"))
    g.add_argument("--mlflow-ui", default="http://127.0.0.1:5000")

    o = commands.add_parser(
        "observations", parents=[common], help="the study's comparisons from a summary"
    )
    o.add_argument("--summary", required=True, type=Path)
    o.add_argument("--json", action="store_true", help="a JSON list (default: Markdown)")
    o.add_argument("--holm", action="store_true", help="Holm-correct across scenarios")
    _power_parser(commands, common)
    return parser


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number of seconds")
    return value


def _power_parser(commands: Any, common: argparse.ArgumentParser) -> None:
    p = commands.add_parser(
        "power", parents=[common], help="trials needed per comparison, from a pilot summary"
    )
    p.add_argument("--summary", required=True, type=Path, help="the pilot (or published) summary")
    p.add_argument("--effect", required=True, type=float, help="absolute difference to detect")
    p.add_argument("--alpha", type=float, default=0.05)
    p.add_argument("--power", type=float, default=0.8)
    p.add_argument(
        "--discordant", type=float, help="assumed discordant proportion where outcomes are unknown"
    )
    p.add_argument("--json", action="store_true", help="a JSON list (default: Markdown)")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from vlmplan import plugins
    from vlmplan.store import set_reader_wait

    set_reader_wait(args.wait_s)
    try:
        plugins.load(args.plugins)
        if args.command == "summary":
            table = summary_mod.from_mlflow(args.tracking_uri, args.experiment)
            summary_mod.write(table, args.out)
            print(
                f"{args.out}: {len(table)} rows ({table[['env', 'model']].drop_duplicates().shape[0]} scenarios)"
            )
        elif args.command == "report":
            from analysis.report import ReportError, write_report

            try:
                written = write_report(
                    summary_mod.read(args.summary),
                    args.out,
                    args.holm,
                    args.tracking_uri,
                    args.experiment,
                    args.mlflow_ui,
                )
            except ReportError as err:  # a full disk, say: the old report stands
                print(f"error: {err}", file=sys.stderr)
                return 1
            print(f"{args.out}: {len(written)} files")
        elif args.command == "guide":
            from analysis.guide import guide

            print(guide(args.tracking_uri, args.experiment, args.report, args.mlflow_ui))
        elif args.command == "power":
            from analysis import power

            try:
                settings = power.PowerSettings(args.effect, args.alpha, args.power, args.discordant)
            except ValueError as err:
                print(f"error: {err}", file=sys.stderr)
                return 2
            needed = power.requirements(summary_mod.read(args.summary), settings)
            sys.stdout.write(
                power.as_json(needed) if args.json else power.markdown(needed, settings)
            )
        else:
            from analysis.observations import observations
            from analysis.report import to_json
            from analysis.sentences import markdown

            found = observations(summary_mod.read(args.summary), args.holm)
            sys.stdout.write(to_json(found) if args.json else markdown(found))
    except (SummaryError, plugins.PluginError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except StoreReadError as err:
        print(f"error: {err}", file=sys.stderr)
        return 4
    except Exception as err:  # a store read outside from_mlflow (the report's figures, guide)
        from vlmplan.store import from_store, resolve_uri, store_failure

        if not from_store(err):
            raise
        uri = resolve_uri(explicit=getattr(args, "tracking_uri", None))
        print(f"error: {store_failure(uri, err)}", file=sys.stderr)
        return 4
    return 0


if __name__ == "__main__":
    sys.exit(main())
