"""Writing results: JSON (NaN as null), long-format CSV and learning-curve figures.

One place for the files that pgjax writes — the command line's, the benchmarks', and the
checkpoints and saved policies of :mod:`pgjax.algos` (this module imports nothing of
pgjax, so any layer may use it). Every writer goes through :func:`write_bytes`, so a
reader never sees half a file, and a failed write leaves the previous one as it was.
An output folder is held by one process at a time (:class:`FolderLock`,
:func:`hold_folder`), so two runs never write into one folder at once.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import pathlib
import warnings
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # matplotlib is imported only to draw (the training extra)
    from matplotlib.figure import Figure

# a file or folder name: a string or a path (pathlib.Path, any os.PathLike)
_StrPath = str | os.PathLike[str]


class OutputError(ValueError):
    """A destination that cannot be written; the message says why."""


def _probe(folder: pathlib.Path) -> str | None:
    """Why files cannot be written in `folder`, or None if they can."""
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".pgjax-probe-"):
            pass
    except OSError as error:
        return error.strerror or str(error)
    return None


def ensure_folder(path: _StrPath) -> pathlib.Path:
    """`path` as a folder that exists (made, with its parents) and can be written to."""
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputError(f"{path}: cannot create the folder ({error.strerror})") from None
    problem = _probe(path)
    if problem:
        raise OutputError(f"{path}: cannot write there ({problem})")
    return path


def ensure_file(path: _StrPath) -> pathlib.Path:
    """`path` as a file that can be written, its missing parent folders made."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, expected a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{path}: exists and cannot be overwritten")
    try:
        ensure_folder(path.parent)
    except OutputError as error:
        raise OutputError(f"{path}: its folder {error}") from None
    return path


def check_destinations(
    *,
    files: Iterable[_StrPath] = (),
    folders: Iterable[_StrPath] = (),
    on_error: Callable[[str], object] | None = None,
) -> None:
    """Every destination made writable before any work; the first that cannot be goes to
    ``on_error(message)`` (e.g. ``argparse.ArgumentParser.error``), or raises."""
    try:
        for folder in folders:
            ensure_folder(folder)
        for file in files:
            ensure_file(file)
    except OutputError as error:
        if on_error is None:
            raise
        on_error(str(error))


LOCK_FILE = ".pgjax.lock"


class FolderInUse(OutputError):
    """A folder that another process holds (:class:`FolderLock`); the message names its pid."""


class FolderLock:
    """One process's exclusive hold on an output folder, against every other process.

    ``fcntl.flock`` on ``folder/.pgjax.lock``, a file that holds the holder's pid. The
    kernel drops the lock when that file closes: at :meth:`release`, or when the process
    ends in any way (SIGKILL included), so a lock file left behind never blocks anyone;
    only a live holder does. Two holds in one process conflict too (each its own open
    file): use :func:`hold_folder` for a process-wide hold.
    """

    def __init__(self, folder: _StrPath) -> None:
        self.folder = pathlib.Path(folder)
        self._file: io.TextIOWrapper | None = None

    def acquire(self) -> FolderLock:
        """Takes the hold at once, or raises :class:`FolderInUse` (never waits).

        Raises:
          FolderInUse: another process holds the folder.
          OutputError: the lock file cannot be opened.
        """
        import fcntl

        try:
            # "a+": made if missing, never truncated before the lock is ours
            file = (self.folder / LOCK_FILE).open("a+")
        except OSError as error:
            raise OutputError(f"{self.folder}: cannot lock the folder ({error.strerror})") from None
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            file.seek(0)
            holder = file.read().strip() or "unknown"
            file.close()
            raise FolderInUse(
                f"{self.folder}: in use by another pgjax process (pid {holder}); wait for it "
                "to end, or use another folder"
            ) from None
        file.seek(0)
        file.truncate()
        file.write(f"{os.getpid()}\n")
        file.flush()
        self._file = file
        return self

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing the file drops the flock
            self._file = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *_: object) -> None:
        self.release()


_HELD: dict[pathlib.Path, FolderLock] = {}


def hold_folder(folder: _StrPath) -> pathlib.Path:
    """`folder` held by this process (:class:`FolderLock`) until :func:`release_folders`
    or the process's end; holding it again is a no-op. ``pgjax.cli.main`` releases every
    hold when its command ends.

    Raises:
      FolderInUse: another process holds the folder.
    """
    path = pathlib.Path(folder).resolve()
    if path not in _HELD:
        _HELD[path] = FolderLock(folder).acquire()
    return path


def release_folders() -> None:
    """Drops every hold of :func:`hold_folder`."""
    while _HELD:
        _HELD.popitem()[1].release()


def write_bytes(path: _StrPath, data: bytes) -> pathlib.Path:
    """`data` to `path` through a temporary file in the same folder, flushed, synced and
    renamed over it: a reader, or a process killed at any moment, sees the old file or
    the new one, never part of either."""
    path = pathlib.Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with temporary.open("wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return path


def nan_as_none(value: Any) -> Any:
    """`value` with every NaN float, at any depth of lists, tuples and dicts, as None."""
    if isinstance(value, dict):
        return {key: nan_as_none(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [nan_as_none(item) for item in value]
    if isinstance(value, np.ndarray):
        return nan_as_none(value.tolist())
    if isinstance(value, np.generic):
        return nan_as_none(value.item())
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def write_text(path: _StrPath, text: str) -> pathlib.Path:
    return write_bytes(path, text.encode())


def write_json(path: _StrPath, contents: Any) -> pathlib.Path:
    """`contents` as indented JSON, NaN as null (strict JSON, readable anywhere)."""
    text = json.dumps(nan_as_none(contents), indent=1, allow_nan=False)
    return write_bytes(path, (text + "\n").encode())


def write_metrics_csv(
    path: _StrPath,
    seeds: Iterable[int],
    columns: dict[str, np.ndarray],
    metrics: dict[str, np.ndarray],
) -> pathlib.Path:
    """Long format: one row per (seed, update), then `columns` (``[updates]`` or
    ``[seeds, updates]``) and `metrics` (``[seeds, updates]``); NaN as an empty cell."""
    return write_text(path, metrics_csv(seeds, columns, metrics))


def metrics_csv(
    seeds: Iterable[int],
    columns: dict[str, np.ndarray],
    metrics: dict[str, np.ndarray],
    *,
    header: bool = True,
) -> str:
    """The text of :func:`write_metrics_csv` (without its header row if not `header`)."""
    clash = sorted(set(columns) & set(metrics) | {"seed", "update"} & set(metrics))
    if clash:
        raise ValueError(f"write_metrics_csv: column names used twice: {clash}")
    names = sorted(metrics)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    if header:
        writer.writerow(["seed", "update", *columns, *names])
    num_updates = next(iter(metrics.values())).shape[1]

    def cell(value):
        value = float(value)
        if math.isnan(value):
            return ""
        return str(int(value)) if value.is_integer() and abs(value) < 2**53 else repr(value)

    for index, seed in enumerate(seeds):
        for update in range(num_updates):
            fixed = [
                cell(values[update] if values.ndim == 1 else values[index, update])
                for values in columns.values()
            ]
            writer.writerow(
                [seed, update + 1, *fixed, *(cell(metrics[name][index, update]) for name in names)]
            )
    return buffer.getvalue()


def _bridged(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points of `y` that are not NaN: a line through them bridges the gaps."""
    keep = ~np.isnan(y)
    return x[keep], y[keep]


def plot_curves(
    path: _StrPath, curves: dict[str, tuple[np.ndarray, np.ndarray]], **labels: Any
) -> pathlib.Path:
    """:func:`curves_figure` as a PNG at `path`."""
    buffer = io.BytesIO()
    curves_figure(curves, **labels).savefig(buffer, format="png", dpi=120)
    return write_bytes(path, buffer.getvalue())


def curves_figure(
    curves: dict[str, tuple[np.ndarray, np.ndarray]],
    *,
    title: str,
    xlabel: str,
    ylabel: str,
    markers: bool = False,
) -> Figure:
    """One line per label: the mean over rows of ``values [rows, points]`` against ``x``,
    with the min–max band over rows when there are several; points with no value (NaN,
    e.g. an update in which no episode completed) are bridged, not left as holes.
    `markers` puts a marker on every point (one per generation, for population methods).
    Drawn on a bare ``matplotlib.figure.Figure``: no pyplot state, no backend change.
    """
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 4))
    axes = figure.subplots()
    for label, (x, values) in curves.items():
        values = np.atleast_2d(np.asarray(values, np.float64))
        rows = values.shape[0]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a point with no value at all
            mean = np.nanmean(values, axis=0)
            low, high = np.nanmin(values, axis=0), np.nanmax(values, axis=0)
        name = label if rows == 1 else f"{label}: mean over {rows} seeds"
        (line,) = axes.plot(
            *_bridged(np.asarray(x), mean),
            marker="o" if markers else None,
            markersize=3,
            label=name,
        )
        if rows > 1:
            keep = ~np.isnan(mean)
            axes.fill_between(
                np.asarray(x)[keep],
                low[keep],
                high[keep],
                alpha=0.2,
                color=line.get_color(),
                label=f"{label}: min–max over seeds",
            )
    axes.set(xlabel=xlabel, ylabel=ylabel, title=title)
    axes.legend(fontsize="small")
    figure.tight_layout()
    return figure
