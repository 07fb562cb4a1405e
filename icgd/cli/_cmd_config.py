"""``icgd config example|schema|reference``: print a complete default config, its JSON Schema
or a Markdown reference. ``icgd config example --from FILE`` prefills the experiment and data
sections from what the dataset file says about itself (the metadata ``icgd inspect`` shows)
and lists, under ``_missing`` and on stderr, the fields it could not find: the config is
refused until they are edited and ``_missing`` removed, so a placeholder is never run as if
it were the microscope's setting."""

import json
import sys
from pathlib import Path

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser("config", help="print an example config or the JSON Schema")
    sub = parser.add_subparsers(dest="config_command", required=True, metavar="WHAT")
    example = sub.add_parser("example", help="a complete config, every field at its default")
    example.add_argument(
        "--from",
        dest="from_file",
        type=Path,
        default=None,
        metavar="FILE",
        help="prefill the experiment and data sections from this dataset file's metadata",
    )
    example.add_argument(
        "--dataset-path", default=None, help="with --from: dataset inside an HDF5 file or zarr"
    )
    example.set_defaults(run=_example)
    schema = sub.add_parser("schema", help="the JSON Schema of the config")
    schema.set_defaults(run=_schema)
    reference = sub.add_parser("reference", help="a Markdown table of every field")
    reference.set_defaults(run=_reference)


def _example(args) -> int:
    from icgd_core.config import example_config

    if args.from_file is not None:
        return _example_from(args.from_file, args.dataset_path)
    sys.stdout.write(example_config().model_dump_json(indent=2) + "\n")
    return 0


# Experiment fields a dataset must supply (the detector sampling: either of two).
_REQUIRED = ("energy_eV", "semiangle_mrad", "scan_step_A", "detector_pixel")


def _example_from(path: Path, dataset_path: str | None) -> int:
    """The example config with the file's metadata in it; ``_missing`` names the rest."""
    from icgd_core.config import DataConfig, example_config
    from icgd_core.io import DatasetError, read_metadata

    try:
        data = DataConfig() if dataset_path is None else DataConfig(dataset_path=dataset_path)
        report = read_metadata(path, data)
    except (DatasetError, OSError, ValueError) as error:
        print(f"icgd config example: {error}", file=sys.stderr)
        return 2
    config = example_config().model_dump(mode="json")
    placeholders = dict(config["experiment"])
    suggested = report["suggested_config"]
    found = suggested["experiment"]
    experiment = dict(placeholders)
    if "detector_pixel_mrad" in found or "detector_pixel_invA" in found:
        experiment["detector_pixel_mrad"] = experiment["detector_pixel_invA"] = None
    experiment.update(found)
    config["experiment"] = experiment
    config["data"].update(suggested["data"])
    missing = []
    for key in _REQUIRED:
        if key == "detector_pixel":
            if "detector_pixel_mrad" not in found and "detector_pixel_invA" not in found:
                missing.append("experiment.detector_pixel_mrad")
        elif key not in found:
            missing.append(f"experiment.{key}")
    if report["scan_shape"] is None:
        missing.append("data.scan_shape")
    if missing:
        config["_missing"] = missing
    sys.stdout.write(json.dumps(config, indent=2, ensure_ascii=False) + "\n")
    if missing:
        shown = ", ".join(f"{m} (placeholder {_placeholder(config, m)})" for m in missing)
        print(
            f"icgd config example: {path} does not say {shown}; edit these and remove "
            '"_missing" (a config with it is refused)',
            file=sys.stderr,
        )
    others = {k: v for k, v in report["metadata"].items() if k not in found}
    if others:
        listed = ", ".join(f"{k}={v}" for k, v in others.items())
        print(f"icgd config example: also in the file (not config fields): {listed}",
              file=sys.stderr)  # fmt: skip
    for problem in report["problems"]:
        print(f"icgd config example: problem: {problem}", file=sys.stderr)
    return 0


def _placeholder(config: dict, dotted: str):
    section, key = dotted.split(".")
    return config[section].get(key)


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
            for key, symbol in (
                ("minimum", "≥"),
                ("exclusiveMinimum", ">"),
                ("maximum", "≤"),
                ("exclusiveMaximum", "<"),
            ):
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
