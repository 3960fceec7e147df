"""Datasets: sharded zarr v3 + parquet index (schema.py), writer, reader, generator, torch loaders."""

from dan.datasets.check import check_dataset, dataset_info, format_info
from dan.datasets.config import GenConfig
from dan.datasets.generator import generate
from dan.datasets.reader import DatasetReader, open_dataset
from dan.datasets.schema import SCHEMA_VERSION

__all__ = ["check_dataset", "dataset_info", "format_info", "GenConfig", "generate", "DatasetReader",
           "open_dataset", "SCHEMA_VERSION"]
