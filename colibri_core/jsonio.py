"""JSON for numpy-carrying records (logs, reports, metrics): one ``default=`` hook for json.dumps."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def json_default(o: Any):
    """``json.dumps(obj, default=json_default)``: arrays -> lists, numpy scalars -> Python,
    paths -> str, enums -> their value."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value"):
        return o.value
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
