"""Bounded memory for row-independent (rows × cols) computations: the rows in blocks.

A stage that compares every element of one set with every element of another (points × minima, candidate
beams × seed beams, clusters × categories) builds the whole matrix at once when it is small, and in row
blocks of at most :data:`BLOCK_ELEMENTS` elements when it is not: the same arithmetic row by row, so the
same result, with memory bounded whatever the sizes (the time stays rows × cols, which the parameter
tree's ``limits`` bound).
"""

from __future__ import annotations

from collections.abc import Iterator

#: Largest (rows × cols) block built at once: 2^20 elements, 8 MiB of float64 per array.
BLOCK_ELEMENTS = 1 << 20


def row_blocks(rows: int, cols: int, budget: int = BLOCK_ELEMENTS) -> Iterator[slice]:
    """Slices covering ``range(rows)`` in order, each with at most ``budget`` elements of ``cols`` columns
    (at least one row per block)."""
    step = max(1, budget // max(cols, 1))
    for start in range(0, rows, step):
        yield slice(start, min(start + step, rows))
