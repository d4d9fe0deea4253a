"""Writing results: the file helpers every report and sweep uses, and the versions recorded with them.

``write_atomic`` writes a file whole or not at all (a temp file and a rename);
``json_bytes`` and ``npz_bytes`` give byte-for-byte reproducible JSON and .npz;
``check_writable`` proves an output directory takes files before any compute;
``package_versions`` is the one record of Python's and the packages' versions.
"""

from __future__ import annotations

import os

import numpy as np

#: Packages whose versions are recorded in every summary.json, manifest and report.
RECORDED_PACKAGES: tuple[str, ...] = ("numpy", "scipy", "scikit-learn", "numba", "llvmlite", "matplotlib", "joblib",
                                      "clear-study")


def package_versions(packages: tuple[str, ...] = RECORDED_PACKAGES, *, absent: str = "not installed") -> dict[str, str]:
    """Versions of Python and of ``packages`` by distribution name, ``absent`` for one not installed."""
    import importlib.metadata
    import platform

    versions = {"python": platform.python_version()}
    for name in packages:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = absent
    return versions


def check_writable(out: str | os.PathLike[str]) -> None:
    """Create ``out`` if needed and prove a file can be written there; ValueError (one line) if not."""
    import tempfile
    from pathlib import Path

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as e:
        raise ValueError(f"--out {os.fspath(out)!r} is not writable: {e.strerror or e}") from None


def write_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same directory and a rename."""
    import tempfile
    from pathlib import Path

    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def json_bytes(data: object) -> bytes:
    """Deterministic, strict (no NaN) pretty JSON."""
    import json

    return (json.dumps(data, indent=2, allow_nan=False) + "\n").encode()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An uncompressed .npz (readable by ``np.load``) with fixed zip timestamps.

    ``np.savez`` stamps each member with the current time, so two identical
    runs would give different files; this writes the same format byte-for-byte
    reproducibly.
    """
    import io
    import zipfile

    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for key in arrays:
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            archive.writestr(info, member.getvalue())
    return buffer.getvalue()


def load_curves(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Every array of a curves.npz, by key."""
    with np.load(path, allow_pickle=False) as npz:
        return {key: npz[key] for key in npz.files}
