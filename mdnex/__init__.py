"""mdnex: dataset toolkit and benchmark harness for the MD-NEX Outdoor-Driving benchmark."""

__version__ = "0.1.0"


def open_dataset(path):
    """Open an MD-NEX dataset folder; see :class:`mdnex.io.reader.Dataset`."""
    from mdnex.io.reader import Dataset

    return Dataset(path)


__all__ = ["__version__", "open_dataset"]
