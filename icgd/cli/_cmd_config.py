"""``icgd config example|schema``: print a complete default config or its JSON Schema."""

import json
import sys

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser("config", help="print an example config or the JSON Schema")
    sub = parser.add_subparsers(dest="config_command", required=True, metavar="WHAT")
    example = sub.add_parser("example", help="a complete config, every field at its default")
    example.set_defaults(run=_example)
    schema = sub.add_parser("schema", help="the JSON Schema of the config")
    schema.set_defaults(run=_schema)


def _example(args) -> int:
    from icgd_core.config import example_config

    sys.stdout.write(example_config().model_dump_json(indent=2) + "\n")
    return 0


def _schema(args) -> int:
    from icgd_core.config import ReconstructionConfig

    sys.stdout.write(json.dumps(ReconstructionConfig.json_schema(), indent=2) + "\n")
    return 0
