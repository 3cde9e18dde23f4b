"""The one error class for bad input data (datasets, release files, examples, images)."""


class DataError(ValueError):
    """Bad or missing input data: a dataset, release file or example that is missing, incomplete or
    corrupt. The message names the dataset, file or example."""
