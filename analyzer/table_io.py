"""How the analysis' tables are written: row groups of a fixed size whatever the batches
they were computed in, a large table as a Parquet dataset folder of parts, small tables
and JSON artefacts in one file each, so that the same data gives the same bytes. The
folder's layout (which file is which) is :mod:`analyzer.artefacts`', which re-exports
these.

:data:`ROW_GROUP_ROWS` and :data:`PART_ROWS` are read from this module when a table is
written or read back (``table_io.PART_ROWS``, never a copy imported by name), so that a
test that makes them small, to split a small analysis into parts, sets them here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pyarrow as pa  # untyped (no py.typed); slow to import, as in _flush
    import pyarrow.parquet as pq

ROW_GROUP_ROWS = 65_536
"""Rows per Parquet row group of the large tables, whatever the batches they were computed
in: the layout, and so the bytes, do not depend on the executor."""

PART_ROWS = 4 * ROW_GROUP_ROWS
"""A table of more rows than this is written as a Parquet dataset folder (``steps/``, of
``part-00000.parquet``...) of this many rows a part, not as one ``steps.parquet``.
pandas, Polars, DuckDB and pyarrow read the folder as one table, in part order."""


def dataset_dir(name: str) -> str:
    """The dataset folder that stands for table ``name`` when it is large:
    ``steps.parquet`` -> ``steps``."""
    return name.removesuffix(".parquet")


def part_name(index: int) -> str:
    return f"part-{index:05d}.parquet"


class TableSink:
    """Writes one table in batches: row groups of :data:`ROW_GROUP_ROWS` rows, into
    ``<name>`` when the table has at most :data:`PART_ROWS` rows, else into parts of the
    folder ``dataset_dir(name)``. ``total`` rows are expected; the batches may have any
    sizes, and the same rows give the same bytes."""

    def __init__(self, folder: Path, name: str, total: int, compression: str = "zstd") -> None:
        self.folder, self.name, self.total = Path(folder), name, int(total)
        self.compression = compression
        self.split = self.total > PART_ROWS
        if self.split:
            (self.folder / dataset_dir(name)).mkdir()
        self._buffer: list[pa.Table] = []
        self._buffered = 0
        self._writer: pq.ParquetWriter | None = None
        self._part_rows = 0
        self._parts = 0
        self.written = 0

    @property
    def relative(self) -> str:
        """What the manifest calls this table: the file, or the folder with a slash."""
        return f"{dataset_dir(self.name)}/" if self.split else self.name

    def write(self, table: pa.Table) -> None:
        if table.num_rows == 0:
            return
        self._buffer.append(table)
        self._buffered += table.num_rows
        while self._buffered >= ROW_GROUP_ROWS:
            self._flush(ROW_GROUP_ROWS)

    def close(self) -> None:
        while self._buffered:
            self._flush(min(self._buffered, ROW_GROUP_ROWS))
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self.written != self.total:
            raise RuntimeError(f"{self.name}: wrote {self.written} rows, expected {self.total}")

    def _flush(self, rows: int) -> None:
        import pyarrow as pa  # slow to import: analyzer.artefacts re-exports this module
        import pyarrow.parquet as pq

        whole = pa.concat_tables(self._buffer)
        head, rest = whole.slice(0, rows), whole.slice(rows)
        self._buffer, self._buffered = ([rest] if rest.num_rows else []), rest.num_rows
        if self._writer is not None and self.split and self._part_rows >= PART_ROWS:
            self._writer.close()
            self._writer = None
        if self._writer is None:
            path = (
                self.folder / dataset_dir(self.name) / part_name(self._parts)
                if self.split
                else self.folder / self.name
            )
            self._parts += 1
            self._part_rows = 0
            self._writer = pq.ParquetWriter(
                path, head.schema, compression=self.compression, write_statistics=True
            )
        self._writer.write_table(head.combine_chunks(), row_group_size=rows)
        self._part_rows += rows
        self.written += rows


def write_parquet(table: pa.Table, path: Path) -> None:
    """A small table in one file (background, importance, faithfulness): zstd, with
    statistics, as the large ones."""
    import pyarrow.parquet as pq  # slow to import, as in _flush

    pq.write_table(table, path, compression="zstd", write_statistics=True)


def write_json(data: object, path: Path) -> None:
    """A JSON artefact as every one is written: sorted keys, indented, one final newline,
    so that the same data gives the same bytes."""
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
