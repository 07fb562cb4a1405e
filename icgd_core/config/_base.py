"""The config's error type and the strict base model every section derives from."""

from pydantic import BaseModel, ConfigDict

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A config that cannot work with the given data; the message names the field and fix.

    ``field`` is the dotted path of the field to change inside a `ReconstructionConfig`
    (``experiment.scan_step_A``), so that a caller can point at it (the service's 422 ``loc``)
    without reading the message; ``None`` when no single field is to blame.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field

    def __reduce__(self):
        """Pickle with the field (keyword-only, so the default reduction would drop it)."""
        return (type(self), self.args, {"field": self.field})


class _Strict(BaseModel):
    model_config = ConfigDict(
        frozen=True, extra="forbid", allow_inf_nan=False, use_attribute_docstrings=True
    )
