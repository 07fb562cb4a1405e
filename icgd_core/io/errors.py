"""The one exception the dataset readers raise for bad input."""

__all__ = ["DatasetError"]


class DatasetError(ValueError):
    """A dataset that cannot be read as given.

    The message names the file, the dataset inside it (or the byte offset) and the fix, so it can
    be shown to the user as is (the service records it as the dataset's ``invalid`` reason).
    """

    def __init__(self, message: str, *, path: str | None = None, dataset: str | None = None):
        super().__init__(message)
        self.path = path
        self.dataset = dataset
