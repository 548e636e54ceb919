"""The board's own little filesystem: ``open`` and ``os`` for the firmware, kept in memory per board."""

from __future__ import annotations

import io
import types


class BoardFS:
    """Files by absolute path; a relative path is taken from "/" as on MicroPython after boot."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}

    @staticmethod
    def _path(path: str) -> str:
        return path if path.startswith("/") else "/" + path

    def open(self, path: str, mode: str = "r", *args, **kwargs):
        key = self._path(path)
        if "r" in mode and "+" not in mode:
            if key not in self.files:
                raise OSError(2, "ENOENT")
            data = self.files[key]
            return io.BytesIO(data) if "b" in mode else io.StringIO(data.decode())
        fs = self

        class _Writer(io.BytesIO if "b" in mode else io.StringIO):  # type: ignore[misc]
            def close(self) -> None:
                value = self.getvalue()
                fs.files[key] = value if isinstance(value, bytes) else value.encode()
                super().close()

        return _Writer()

    def os_module(self) -> types.ModuleType:
        m = types.ModuleType("os")

        def remove(path: str) -> None:
            key = self._path(path)
            if key not in self.files:
                raise OSError(2, "ENOENT")
            del self.files[key]

        m.remove = remove
        m.listdir = lambda path="/": sorted(p.rsplit("/", 1)[1] for p in self.files)
        return m
