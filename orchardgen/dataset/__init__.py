"""Datasets of tree-split Parquet shards. ``orchardgen.dataset.open(DATA)`` reads one."""


def open(data_dir):  # noqa: A001 - the public name the docs promise: orchardgen.dataset.open
    """Open a finished dataset directory (see :mod:`orchardgen.dataset.reader`)."""
    from orchardgen.dataset.reader import open_dataset

    return open_dataset(data_dir)
