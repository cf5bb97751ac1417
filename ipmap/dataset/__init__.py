"""Training datasets: sharded HDF5 export, reading, validation (schema in ``schema.py``)."""

from ipmap.dataset.reader import DatasetReader, Sample
from ipmap.dataset.validate import validate
from ipmap.dataset.writer import export_dataset

__all__ = ["DatasetReader", "Sample", "export_dataset", "validate"]
