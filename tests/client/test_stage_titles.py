"""The client's progress bars are named by the stage titles of the status document (the
worker's), not by a table of the client's own."""

from __future__ import annotations

from icgd.client._jobs import _StageBars
from worker.store import StageProgress, StageStatus


def test_each_bar_is_named_by_the_documents_title(capsys) -> None:
    stages = [
        StageProgress("stage1", "stage 1: a title from the server", StageStatus.DONE, 2, 2),
        StageProgress("stage2", "stage 2: another one", StageStatus.RUNNING, 1, 3),
    ]
    document = {
        "status": "running",
        "stages": [
            *(s.to_json() for s in stages),
            {"name": "stage3", "status": "pending", "added_by_a_newer_server": 1},
        ],
    }
    bars = _StageBars("0123456789", enabled=True)
    bars.show(document)
    bars.close()
    err = capsys.readouterr().err
    assert "01234567 stage 1: a title from the server" in err
    assert "01234567 stage 2: another one" in err
    assert "stage3" not in err  # pending: no bar yet
