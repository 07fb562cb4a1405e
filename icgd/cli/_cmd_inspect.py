"""``icgd inspect FILE... [--json]``: what a dataset file says about itself, without reading
its frames: format, shape, axis order, scan and detector shape, the acquisition metadata it
carries, and a config fragment (``experiment`` and ``data``) to start from.

The metadata come from :func:`icgd_core.io.read_metadata` (the same readers, with the same
security rules, as a reconstruction); this command only presents them. Exit code 2 when a
file cannot be read.
"""

import argparse
import json
import sys
from pathlib import Path

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "inspect",
        help="show a dataset's shape, layout, metadata and a config fragment (no frames read)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "files",
        nargs="+",
        type=Path,
        metavar="FILE",
        help=".h5/.emd/.nxs, .npy, .zarr, .mib/.hdr, EMPAD .xml, .tif, .dm3/.dm4",
    )
    parser.add_argument("--json", action="store_true", help="one JSON document (a list)")
    parser.add_argument(
        "--dataset-path", default=None, help="dataset inside an HDF5 file or zarr group"
    )
    parser.add_argument(
        "--axis-order", default=None, help="data.axis_order (auto, frames_first, frames_last...)"
    )
    parser.set_defaults(run=_run)


def _fmt(value) -> str:
    if isinstance(value, list | tuple):
        return "×".join(str(v) for v in value)
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _text(report: dict) -> str:
    lines = [f"{report['path']}"]
    rows = [
        ("format", report["format"]),
        ("dataset", report["dataset_path"]),
        ("shape", f"{_fmt(report['shape'])} {report['dtype']}"),
        ("axis order", f"{report['axis_order']} ({report['axis_order_source']})"),
        ("detector transform", report["detector_transform"]),
        ("frames", report["n_frames"]),
        ("scan shape", "unknown" if report["scan_shape"] is None
         else f"{_fmt(report['scan_shape'])} ({report['scan_shape_source']})"),
        ("detector", f"{_fmt(report['detector_shape'])} px"),
        ("frames skipped", report["frames_skipped"]),
        ("extra frames", report["extra_frames"]),
    ]  # fmt: skip
    for key, value in rows:
        if value is not None:
            lines.append(f"  {key:<20}{value}")
    metadata = report["metadata"]
    lines.append("  metadata" + ("" if metadata else "            none found"))
    for key, value in metadata.items():
        lines.append(f"    {key:<22}{_fmt(value)}")
    for problem in report["problems"]:
        lines.append(f"  problem: {problem}")
    fragment = json.dumps(report["suggested_config"], indent=2, ensure_ascii=False)
    lines.append("  suggested config:")
    lines.extend("    " + line for line in fragment.splitlines())
    return "\n".join(lines)


def _run(args) -> int:
    from pydantic import ValidationError

    from icgd_core.config import DataConfig
    from icgd_core.io import DatasetError, read_metadata

    settings = {}
    if args.dataset_path is not None:
        settings["dataset_path"] = args.dataset_path
    if args.axis_order is not None:
        settings["axis_order"] = args.axis_order
    try:
        data = DataConfig.model_validate(settings)
    except ValidationError as error:
        print(f"icgd inspect: {error}", file=sys.stderr)
        return 2
    reports, failed = [], 0
    for path in args.files:
        try:
            report = read_metadata(path, data)
        except (DatasetError, OSError) as error:
            failed += 1
            print(f"icgd inspect: {error}", file=sys.stderr)
            if args.json:
                reports.append({"path": str(path), "error": str(error)})
            continue
        reports.append(report)
        if not args.json:
            print(_text(report))
    if args.json:
        print(json.dumps(reports, indent=2, ensure_ascii=False, default=str))
    return 2 if failed else 0
