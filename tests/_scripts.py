"""Load the repository's scripts (benchmarks/, tools/) as modules, for the tests of their helpers."""
import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load_script(relpath: str):
    """The script at ``REPO / relpath`` as a fresh module; its folder goes on ``sys.path`` first,
    since the benchmark scripts import their sibling ``_common``."""
    path = REPO / relpath
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location(f"script_{path.parent.name}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
