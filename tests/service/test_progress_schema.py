"""The service's progress schema is the store's progress record, field for field, and a record
the worker produced comes back through it unchanged."""

from __future__ import annotations

import dataclasses

import pydantic
import pytest

from service.jobs import JobDocument, StageDocument, StageMetricsDocument
from worker.progress import ProgressTracker, StageSpec
from worker.store import ProgressRecord, StageMetrics, StageProgress


@pytest.mark.parametrize(
    ("schema", "record"),
    [(StageDocument, StageProgress), (StageMetricsDocument, StageMetrics)],
)
def test_the_schema_names_exactly_the_record_fields(schema, record) -> None:
    assert list(schema.model_fields) == [f.name for f in dataclasses.fields(record)]


def test_the_status_document_carries_the_record_fields_it_shows() -> None:
    shown = {"progress", "stage", "stages", "message", "eta_s"}
    assert shown <= set(JobDocument.model_fields)
    assert shown <= {f.name for f in dataclasses.fields(ProgressRecord)}


def test_a_worker_record_round_trips_through_the_schema() -> None:
    clock = iter(float(t) for t in range(1_700_000_000, 1_700_000_100))
    tracker = ProgressTracker(
        [StageSpec("stage1", "stage 1: ePIE", 2), StageSpec("stage2", "stage 2: GD", 3)],
        5,
        clock=lambda: next(clock),
    )
    tracker.report("stage1", 2, 1, 0.5, 0.0)
    tracker.report("stage2", 1, 2, 0.25, 0.125)
    for stage in tracker.record().stages:
        document = StageDocument.of(stage)
        assert document.model_dump(mode="json") == stage.to_json()
        assert StageProgress.from_json(document.model_dump(mode="json")) == stage
    assert [StageDocument.of(s).title for s in tracker.record().stages] == [
        "stage 1: ePIE",
        "stage 2: GD",
    ]


def test_the_schema_refuses_unknown_fields() -> None:
    stage = StageProgress("stage1", "stage 1").to_json()
    with pytest.raises(pydantic.ValidationError, match="extra"):
        StageDocument.model_validate({**stage, "colour": "red"})
    with pytest.raises(pydantic.ValidationError, match="extra"):
        StageMetricsDocument.model_validate({"error": None, "position_update_rms_A": 0, "x": 1})
