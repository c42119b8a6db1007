""":func:`write_json`: indented JSON written atomically (temp file + rename), numpy values as
numbers.
"""
from __future__ import annotations

import numpy as np


def write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON atomically (temp file + rename); numpy values become numbers."""
    import json
    import os

    path = str(path)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=2, default=_json_default)
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
