"""The results store's former name: the store is `bench.store` (read by the report and written by the sweep, so
neither imports the other); this keeps `bench.sweep.store` importable for code and docs that name it."""
from bench.store import FORMAT_VERSION, Store, _canonical, _jsonable, cell_key  # noqa: F401

__all__ = ["FORMAT_VERSION", "Store", "cell_key"]
