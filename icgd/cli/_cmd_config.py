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
    reference = sub.add_parser("reference", help="a Markdown table of every field")
    reference.set_defaults(run=_reference)


def _example(args) -> int:
    from icgd_core.config import example_config

    sys.stdout.write(example_config().model_dump_json(indent=2) + "\n")
    return 0


def _schema(args) -> int:
    from icgd_core.config import ReconstructionConfig

    sys.stdout.write(json.dumps(ReconstructionConfig.json_schema(), indent=2) + "\n")
    return 0


def reference_markdown() -> str:
    """A Markdown reference of every config field (section, field, default, bounds, meaning)."""
    from icgd_core.config import ReconstructionConfig

    schema = ReconstructionConfig.json_schema()
    defs = schema["$defs"]
    lines = ["| field | default | bounds | meaning |", "|---|---|---|---|"]

    def ref_name(spec: dict) -> str | None:
        for candidate in [spec, *spec.get("anyOf", []), *spec.get("allOf", [])]:
            if "$ref" in candidate:
                return candidate["$ref"].rsplit("/", 1)[1]
        return None

    def bounds(spec: dict) -> str:
        parts = []
        for option in [spec, *spec.get("anyOf", [])]:
            for key, symbol in (("minimum", "≥"), ("exclusiveMinimum", ">"),
                                ("maximum", "≤"), ("exclusiveMaximum", "<")):
                if key in option:
                    parts.append(f"{symbol} {option[key]:g}")
            if "enum" in option:
                parts.append(" \\| ".join(map(str, option["enum"])))
        return ", ".join(parts)

    def walk(model: dict, prefix: str) -> None:
        for name, spec in model.get("properties", {}).items():
            nested = ref_name(spec)
            target = defs.get(nested, {}) if nested else {}
            if target.get("type") == "object":
                walk(target, f"{prefix}{name}.")
                continue
            shown = dict(spec)
            if nested:
                shown.update(target)
            default = (
                json.dumps(spec["default"], ensure_ascii=False) if "default" in spec else "required"
            )
            text = (spec.get("description") or "").replace("|", "\\|").replace("\n", " ")
            lines.append(f"| `{prefix}{name}` | {default} | {bounds(shown)} | {text} |")

    walk(schema, "")
    return "\n".join(lines) + "\n"


def _reference(args) -> int:
    sys.stdout.write(reference_markdown())
    return 0
