"""Files on disk: atomic output (a file appears complete at its path, or not at all), and what an input
file holds, in words, for an error message that says more than "could not read it"."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "describe_file", "remove_temporaries"]

# temporaries of writes in progress, for `remove_temporaries` (an interrupt that ends the process without
# unwinding, so without atomic_path's own clean-up)
_TEMPORARIES: set[Path] = set()

_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is moved to ``path``, on any error removed.

    An existing ``path`` is a ``FileExistsError`` unless ``overwrite`` (checked before and, through a
    hard link, again at the moment of the move), and is left untouched when the write fails.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{str(path)!r} is a directory; give the path of a file to write")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{str(path)!r} already exists; pass overwrite=True (--force) to replace it")
    parent = path.parent
    if not parent.is_dir():
        raise FileNotFoundError(f"directory {str(parent)!r} does not exist; cannot write {str(path)!r}")
    temporary = _create_temporary(path)
    try:
        yield temporary
        with open(temporary, "rb") as written:
            os.fsync(written.fileno())
        _move_into_place(temporary, path, overwrite=overwrite)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    finally:
        _TEMPORARIES.discard(temporary)
    _sync_directory(parent)


def remove_temporaries() -> None:
    """Remove the temporary files of every write in progress; safe to call from another thread."""
    for temporary in list(_TEMPORARIES):
        try:
            temporary.unlink(missing_ok=True)
        except OSError:
            pass


def _create_temporary(path: Path) -> Path:
    # os.open rather than tempfile.mkstemp: mkstemp's 0600 mode would survive the rename, where a file
    # written in place gets the user's umask
    for _ in range(100):
        # ends in the target's suffix + ".tmp", so "*.nc.tmp" in .gitignore covers it
        temporary = path.with_name(f".{path.stem}.{secrets.token_hex(6)}{path.suffix}.tmp")
        _TEMPORARIES.add(temporary)  # before it exists: an interrupt between the two leaves nothing behind
        try:
            os.close(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            _TEMPORARIES.discard(temporary)
            continue
        except BaseException:
            _TEMPORARIES.discard(temporary)
            raise
        return temporary
    raise FileExistsError(f"could not create a temporary file beside {str(path)!r}")


def _move_into_place(temporary: Path, path: Path, *, overwrite: bool) -> None:
    if overwrite:
        os.replace(temporary, path)
        return
    # a hard link fails if path appeared since the first check; os.replace would clobber it
    try:
        os.link(temporary, path)
    except FileExistsError:
        raise FileExistsError(f"{str(path)!r} already exists; pass overwrite=True (--force) to replace it") from None
    except OSError:
        # a file system without hard links: fall back on check-then-rename
        if path.exists():
            raise FileExistsError(f"{str(path)!r} already exists; pass overwrite=True (--force) to replace it") from None
        os.replace(temporary, path)
    else:
        temporary.unlink()


def _sync_directory(directory: Path) -> None:
    """Persist the rename itself (POSIX); a no-op where directories cannot be opened."""
    try:
        descriptor = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def describe_file(path: str | os.PathLike) -> tuple[str, str]:
    """What ``path`` holds: ``(kind, words)``, the words ready for "it is ...".

    ``kind`` is one of ``"dataset"``, ``"posterior"``, ``"inferencedata"``, ``"netcdf4"``, ``"netcdf3"``,
    ``"damaged"``, ``"empty"``, ``"csv"``, ``"text"``, ``"binary"`` or ``"unreadable"``.  Only called
    once reading has failed, so it may be slower than the read it explains (h5py is imported here).
    """
    try:
        with open(path, "rb") as file:
            head = file.read(4096)
    except OSError as error:
        return "unreadable", f"a file that cannot be opened ({error.strerror or error})"
    if not head:
        return "empty", "an empty file"
    if head.startswith(b"CDF") and head[3:4] in (b"\x01", b"\x02", b"\x05"):
        return "netcdf3", "a NetCDF-3 (classic) file; bayes-rmab writes and reads NetCDF-4"
    if head.startswith(_HDF5_SIGNATURE):
        return _describe_hdf5(path)
    if b"\0" not in head:
        try:
            first_line = head.decode("utf-8-sig").splitlines()[0]
        except (UnicodeDecodeError, IndexError):
            return "binary", "not a NetCDF file"
        if any(delimiter in first_line for delimiter in ",;\t"):
            return "csv", "a CSV (text) file, not a NetCDF file"
        return "text", "a text file, not a NetCDF file"
    return "binary", "not a NetCDF file"


def _describe_hdf5(path) -> tuple[str, str]:
    import h5py

    try:
        with h5py.File(path, "r") as file:
            version = file.attrs.get("format")
            if isinstance(version, bytes):
                version = version.decode(errors="replace")
            if isinstance(version, str) and version.startswith("bayes-rmab-dataset"):
                return "dataset", "a bayes-rmab dataset (from 'bayes-rmab ingest' or 'simulate')"
            if "posterior" in file:
                if "bayes_rmab_method" in file["posterior"].attrs:
                    return "posterior", "a bayes-rmab posterior (from 'bayes-rmab fit')"
                return "inferencedata", "an ArviZ InferenceData file not written by bayes-rmab"
            return "netcdf4", "a NetCDF-4 file that is neither a bayes-rmab dataset nor a posterior"
    except OSError as error:
        # h5py's message says what is wrong ("truncated file: eof = ..."); keep its first clause
        reason = str(error).split("(", 1)[-1].rstrip(")") if "(" in str(error) else str(error)
        return "damaged", f"a damaged or truncated HDF5 (NetCDF-4) file ({reason})"
