"""The `JobStore` contract implemented once in SQL; the backends supply connections and
encodings.

`SqlJobStore` joins the record modules, each over the shared base (`_sqlbase`: connections,
the transaction helper, migrations): jobs and their life cycle (`_jobs`), datasets
(`_datasets`), uploads (`_uploads`) and API tokens (`_tokens`).
"""

from __future__ import annotations

from ._datasets import DatasetRecords
from ._jobs import JobRecords
from ._tokens import TokenRecords
from ._uploads import UploadRecords

__all__ = ["SqlJobStore"]


class SqlJobStore(JobRecords, DatasetRecords, UploadRecords, TokenRecords):
    """Shared SQL implementation of `JobStore`; subclasses are the backends."""
