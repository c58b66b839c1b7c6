"""A MATLAB level-5 MAT-file writer for the CS-LSTM ``.mat`` layout (``pipeline.mat_layout``): element by
element in one pass, little-endian, uncompressed, with no time stamp (same input, same bytes); numeric
arrays streamed column by column or into a reserved region, so no (N, 47) copy is ever made.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from xtrack.pipeline.errors import InputError

# MAT level-5 codes (MATLAB "MAT-File Format", 2018)
_MI_INT8, _MI_UINT16, _MI_INT32, _MI_UINT32, _MI_SINGLE, _MI_DOUBLE, _MI_MATRIX = 1, 4, 5, 6, 7, 9, 14
_MX_CELL, _MX_CHAR, _MX_DOUBLE, _MX_SINGLE = 1, 4, 6, 7
_DTYPES = {np.dtype("float32"): (_MI_SINGLE, _MX_SINGLE), np.dtype("float64"): (_MI_DOUBLE, _MX_DOUBLE)}
_MAX_ELEMENT = 2**32 - 1


def _pad(n: int) -> int:
    return (n + 7) // 8 * 8


def _name_bytes(name: str) -> bytes:
    """The array-name subelement (small-element form up to 4 characters, as MATLAB writes it)."""
    raw = name.encode("ascii")
    if len(raw) <= 4:
        return struct.pack("<HH", _MI_INT8, len(raw)) + raw.ljust(4, b"\0")
    return struct.pack("<II", _MI_INT8, len(raw)) + raw.ljust(_pad(len(raw)), b"\0")


def _header(cls: int, dims: tuple[int, int], name: str, content: int) -> bytes:
    """miMATRIX tag + array flags + dimensions + name; ``content`` = bytes that follow (data subelements)."""
    body = struct.pack("<IIII", _MI_UINT32, 8, cls, 0) + struct.pack("<IIii", _MI_INT32, 8, *dims) + _name_bytes(name)
    size = len(body) + content
    if size > _MAX_ELEMENT:
        raise InputError(None, f"variable {name or 'cell'} needs {size / 2**30:.1f} GiB, above the MAT level-5 "
                               "limit of 4 GiB per variable")
    return struct.pack("<II", _MI_MATRIX, size) + body


def _numeric_size(name: str, shape: tuple[int, int], dtype) -> int:
    """Bytes of a numeric array element (tag included)."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return len(_header(_DTYPES[np.dtype(dtype)][1], shape, name, 0)) + 8 + _pad(nbytes)


def _numeric_header(name: str, shape: tuple[int, int], dtype) -> bytes:
    mi, mx = _DTYPES[np.dtype(dtype)]
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return _header(mx, shape, name, 8 + _pad(nbytes)) + struct.pack("<II", mi, nbytes)


_EMPTY = _numeric_header("", (0, 0), np.float64)  # MATLAB's [] (a 0 x 0 double), what unset cells hold


@dataclass
class Cells:
    """A cell array to write: ``shape`` (rows, cols); ``cells`` {(i, j) 0-based: (n, r) C-ordered array}, each
    written as the r x n MATLAB array it is the transpose of (the layout's 3 x n tracks from (n, 3) rows, no
    copy); all other cells ``[]``. float32 -> single, float64 -> double."""

    shape: tuple[int, int]
    cells: dict[tuple[int, int], np.ndarray]


@dataclass
class Region:
    """The data of a reserved numeric variable (``MatWriter.reserve_columns``), column-major at ``start``."""

    f: object
    start: int
    n_rows: int
    n_cols: int
    dtype: np.dtype
    end: int

    def write_rows(self, row0: int, block: np.ndarray) -> None:
        """Rows ``row0 .. row0 + len(block)`` (block (k, n_cols)): one contiguous run per column."""
        if block.shape[0] == 0:
            return
        if block.shape[1] != self.n_cols or row0 + block.shape[0] > self.n_rows:
            raise AssertionError(f"block {block.shape} at row {row0} outside ({self.n_rows}, {self.n_cols})")
        item = self.dtype.itemsize
        for c in range(self.n_cols):
            self.f.seek(self.start + (c * self.n_rows + row0) * item)
            self.f.write(memoryview(np.ascontiguousarray(block[:, c], dtype=self.dtype)).cast("B"))


class MatWriter:
    """Writes a level-5 MAT-file variable by variable into an open binary file (sizes are computed first,
    so a variable is streamed without being copied whole)."""

    def __init__(self, f, text: str = "MATLAB 5.0 MAT-file, written by xtrack export-mat"):
        self.f = f
        f.write(text.encode("ascii").ljust(116, b" ")[:116] + b"\0" * 8 + struct.pack("<H", 0x0100) + b"IM")

    def numeric_columns(self, name: str, n_rows: int, columns: Iterable[Iterable[np.ndarray]], n_cols: int,
                        dtype=np.float32) -> None:
        """An (n_rows, n_cols) array given column by column, each column as a sequence of pieces (MATLAB stores
        column-major, so no (n_rows, n_cols) copy is ever made)."""
        dtype = np.dtype(dtype)
        self.f.write(_numeric_header(name, (n_rows, n_cols), dtype))
        written = 0
        for col in columns:
            for piece in col:
                a = np.ascontiguousarray(piece, dtype=dtype)
                self.f.write(memoryview(a).cast("B"))
                written += a.nbytes
        if written != n_rows * n_cols * dtype.itemsize:
            raise AssertionError(f"{name}: wrote {written} bytes, expected {n_rows * n_cols * dtype.itemsize}")
        self.f.write(b"\0" * (_pad(written) - written))

    def reserve_columns(self, name: str, n_rows: int, n_cols: int, dtype=np.float32) -> Region:
        """An (n_rows, n_cols) array whose data are written later, in any order, by ``Region.write_rows``;
        the writer continues after it (``resume``)."""
        dtype = np.dtype(dtype)
        self.f.write(_numeric_header(name, (n_rows, n_cols), dtype))
        start = self.f.tell()
        nbytes = n_rows * n_cols * dtype.itemsize
        region = Region(self.f, start, n_rows, n_cols, dtype, start + _pad(nbytes))
        self.resume(region)
        return region

    def resume(self, region: Region) -> None:
        """Continue writing after ``region`` (its unwritten bytes read as zeros)."""
        self.f.seek(region.end)
        if region.end > region.start:  # the file must reach the region's end even if nothing follows
            self.f.seek(region.end - 1)
            self.f.write(b"\0")

    def cells(self, name: str, c: Cells) -> None:
        """A cell array (column-major order of cells, as MATLAB stores it)."""
        content = 0
        for a in c.cells.values():
            content += _numeric_size("", a.shape[::-1], a.dtype)
        content += (c.shape[0] * c.shape[1] - len(c.cells)) * len(_EMPTY)
        self.f.write(_header(_MX_CELL, c.shape, name, content))
        keys = sorted(c.cells, key=lambda k: (k[1], k[0]))
        pos = 0  # column-major index of the next cell
        for i, j in keys:
            k = j * c.shape[0] + i
            if k > pos:
                self.f.write(_EMPTY * (k - pos))
            a = np.ascontiguousarray(c.cells[(i, j)])  # (n, r): its C order is the r x n array's column order
            self.f.write(_numeric_header("", a.shape[::-1], a.dtype))
            self.f.write(memoryview(a).cast("B"))
            self.f.write(b"\0" * (_pad(a.nbytes) - a.nbytes))
            pos = k + 1
        total = c.shape[0] * c.shape[1]
        if total > pos:
            self.f.write(_EMPTY * (total - pos))

    def text(self, name: str, text: str) -> None:
        """A 1 x n char array (ASCII)."""
        raw = np.frombuffer(text.encode("ascii"), np.uint8).astype("<u2")
        self.f.write(_header(_MX_CHAR, (1, raw.size), name, 8 + _pad(raw.nbytes)))
        self.f.write(struct.pack("<II", _MI_UINT16, raw.nbytes) + raw.tobytes() + b"\0" * (_pad(raw.nbytes) - raw.nbytes))


def iter_blocks(blocks: list[np.ndarray], n_cols: int) -> Iterator[Iterator[np.ndarray]]:
    """Column-wise pieces of row blocks (k, n_cols) stacked in order: what ``numeric_columns`` takes."""
    for c in range(n_cols):
        yield (b[:, c] for b in blocks)
