"""Reference data shipped with torchsph (copied unchanged from the project's shared/reference,
each CSV opening with '#' lines that give its source; see SOURCES.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

DATA = Path(__file__).parent


def load_csv(name: str) -> np.ndarray:
    """A reference CSV as a numpy structured array (columns by header name)."""
    path = DATA / name
    if not path.exists():
        raise FileNotFoundError(f"reference data file {name!r} not found in {DATA}")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return np.genfromtxt(lines, delimiter=",", names=True)
