"""Which format a record is, from its first bytes (the extension only names what they do not).

Magic numbers: TDMS ``TDSm`` (a segment's lead-in tag; the ``.tdms_index`` beside it starts
``TDSh``), ASAM MDF ``MDF     `` (``UnFinMF `` while the logger still writes it), Parquet
``PAR1``, Arrow IPC / Feather v2 ``ARROW1``, HDF5 ``\\x89HDF\\r\\n\\x1a\\n``, Campbell TOB1
``"TOB1"`` (a text header over binary records). Anything else is text
(a CSV, a logger's TOA5), read by :mod:`pipeline.core.csvimport`.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.core.errors import DataError

#: format → (magic bytes, the package that reads it, its pip name)
BINARY = {
    "tdms": (b"TDSm", "nptdms", "npTDMS"),
    "mdf": (b"MDF     ", "asammdf", "asammdf"),
    "parquet": (b"PAR1", "pyarrow", "pyarrow"),
    "arrow": (b"ARROW1", "pyarrow", "pyarrow"),
    "hdf5": (b"\x89HDF\r\n\x1a\n", "h5py", "h5py"),
    "tob1": (b'"TOB1"', "numpy", "numpy"),
}
_NAMES = {"tdms": "NI TDMS", "mdf": "ASAM MDF", "parquet": "Apache Parquet",
          "arrow": "Apache Arrow IPC (Feather)", "hdf5": "HDF5",
          "tob1": "Campbell Scientific TOB1"}
_BY_SUFFIX = {".tdms": "tdms", ".mf4": "mdf", ".mdf": "mdf", ".dat": None, ".parquet": "parquet",
              ".pq": "parquet", ".feather": "arrow", ".arrow": "arrow", ".h5": "hdf5",
              ".hdf5": "hdf5", ".hdf": "hdf5"}


def describe(fmt: str) -> str:
    """A format's name as messages write it.

    Parameters
    ----------
    fmt : str
        A key of :data:`BINARY` (or any other string, returned as given).

    Returns
    -------
    str
    """
    return _NAMES.get(fmt, fmt)


def detect(head: bytes, path: str) -> str:
    """The format of a file, told by its first bytes.

    Parameters
    ----------
    head : bytes
        The file's first bytes (at least 8).
    path : str
        The file's name: its extension is checked against the bytes, and errors name it.

    Returns
    -------
    str
        A key of :data:`BINARY`, or ``"text"``.

    Raises
    ------
    DataError
        An MDF file left unfinished by its logger, or a file whose extension names a binary
        format its bytes are not (a truncated or mislabelled file).
    """
    for fmt, (magic, _, _) in BINARY.items():
        if head.startswith(magic):
            return fmt
    if head.startswith(b"UnFinMF "):
        raise DataError(f"{path}: an unfinalised MDF file (the logger did not close it): "
                        "finalise it with the logger's software or asammdf first")
    if head.startswith(b"TDSh"):
        raise DataError(f"{path}: a TDMS index file (.tdms_index): give the .tdms beside it")
    want = _BY_SUFFIX.get(Path(path).suffix.lower())
    if want is not None and b"\x00" in head:
        raise DataError(f"{path}: named like {describe(want)} but does not start with its "
                        f"magic bytes {BINARY[want][0]!r} (got {head[:8]!r}): a truncated or "
                        "mislabelled file")
    return "text"


def require(fmt: str, path: str):
    """Import the package that reads ``fmt``; DataError naming it (and pip's name) if absent."""
    import importlib

    _, module, pip_name = BINARY[fmt]
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise DataError(f"{path}: a {describe(fmt)} file needs the Python package {pip_name!r}, "
                        f"which is not installed ({exc}): pip install {pip_name}") from None
