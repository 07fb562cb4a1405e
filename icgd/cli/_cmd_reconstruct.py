"""``icgd reconstruct INPUT --config CFG --out OUT.zarr``: run the workflow locally, no server."""

import json
import sys
from pathlib import Path

__all__ = ["register"]


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "reconstruct", help="run a reconstruction locally and write a zarr result"
    )
    parser.add_argument("input", type=Path, help="4D-STEM dataset (.h5/.emd, .npy, .zarr, .mib)")
    parser.add_argument("--config", type=Path, required=True, help="config JSON file")
    parser.add_argument("--out", type=Path, required=True, help="result zarr group to write")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=_run)


def _run(args) -> int:
    from pydantic import ValidationError
    from tqdm import tqdm

    from icgd_core.config import ConfigError, ReconstructionConfig
    from icgd_core.io import DatasetError, load_dataset
    from icgd_core.results import write_results
    from icgd_core.workflow import reconstruct

    try:
        config = ReconstructionConfig.model_validate(json.loads(args.config.read_text()))
        dataset = load_dataset(args.input, config.data, config.experiment, single_use=True)
    except (OSError, json.JSONDecodeError, ValidationError, DatasetError) as error:
        print(f"icgd reconstruct: {error}", file=sys.stderr)
        return 2
    bar = tqdm(total=config.schedule.total, disable=args.quiet, file=sys.stderr, unit="it")

    def progress(report) -> None:
        bar.set_description(report.stage.display_title, refresh=False)
        bar.set_postfix(error=f"{report.error:.3g}", dr=f"{report.position_update_rms_A:.3g}Å",
                        refresh=False)
        bar.n = report.iteration + 1
        bar.total = report.iterations_total
        bar.refresh()

    try:
        result = reconstruct(dataset, config, callback=progress)
    except ConfigError as error:
        bar.close()
        print(f"icgd reconstruct: {error}", file=sys.stderr)
        return 2
    bar.close()
    write_results(result, args.out, attrs={"dataset_sha256": dataset.sha256})
    print(f"wrote {args.out}", file=sys.stderr)
    return 0
