"""Helpers the study scripts share: Markdown / CSV tables and a step counter.

Not part of jaxsim: studies import it as a sibling module (``python studies/x.py`` puts
``studies/`` on the module path).
"""

from __future__ import annotations

import csv
import math
import time
from typing import Any, Sequence

import numpy as np


def fmt(v: Any, digits: int = 6) -> str:
    """A table cell: strings as they are, booleans as yes / no, numbers in ``digits`` digits."""
    if v is None:
        return ""
    if isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    v = float(v)
    if math.isnan(v):
        return "NaN"
    return f"{v:.{digits}g}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """GitHub Markdown table of already-formatted or numeric cells."""
    # A pipe inside a cell (|y - yinit|) would end the cell: escape it.
    cells = [[fmt(c).replace("|", "\\|") for c in r] for r in rows]
    lines = ["| " + " | ".join(h.replace("|", "\\|") for h in header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in cells]
    return "\n".join(lines)


def write_table(path_stem: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Write ``path_stem``.md and ``path_stem``.csv; returns the Markdown."""
    md = markdown_table(header, rows)
    with open(path_stem + ".md", "w") as f:
        f.write(md + "\n")
    with open(path_stem + ".csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([fmt(c, 10) if not isinstance(c, str) else c for c in r])
    return md


class Steps:
    """Numbered progress lines ``[k/total] what (elapsed s)`` for a study's stages."""

    def __init__(self, total: int, quiet: bool = False):
        self.total, self.k, self.t0, self.quiet = total, 0, time.perf_counter(), quiet

    def step(self, what: str) -> None:
        self.k += 1
        if not self.quiet:
            print(f"[{self.k}/{self.total}] {what} ({time.perf_counter() - self.t0:.1f} s)", flush=True)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0
