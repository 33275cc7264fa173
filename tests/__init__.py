"""The test suite; its folders mirror the packages they test (bench/, methods/, data_collection/)."""
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
