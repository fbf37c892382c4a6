"""TOML files (maps, groups, settings) with errors that name the file and the line.

``tomllib`` reports the line of a syntax error, but not where a parsed key came from; semantic errors
(an unknown shape name, a negative weight) find their line here by searching the text for the key.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any


class TomlDocument:
    """A parsed TOML file that can say on which line a key was written.

    Parameters
    ----------
    path : path to the file (UTF-8).

    Raises
    ------
    ValueError
        ``"<path>: no such file"``, ``"<path>: not UTF-8 text"`` or ``"<path>: <syntax error> (at line N, column C)"``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ValueError(f"{self.path}: no such file") from None
        except IsADirectoryError:
            raise ValueError(f"{self.path}: is a folder, expected a TOML file") from None
        except UnicodeDecodeError:
            raise ValueError(f"{self.path}: not UTF-8 text, expected a TOML file") from None
        try:
            self.data: dict[str, Any] = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{self.path}: TOML syntax error: {exc}") from None
        self._lines = self.text.splitlines()

    def line_of(self, *keys: str) -> int | None:
        """1-based line where the last of ``keys`` is written (searching after the earlier ones), or None."""
        start = 0
        found: int | None = None
        for key in keys:
            pattern = re.compile(r'(^|[\s\[{.,])("' + re.escape(key) + r'"|\'' + re.escape(key) + r"'|"
                                 + re.escape(key) + r")\s*(=|\]|\.)")
            for i in range(start, len(self._lines)):
                code = self._lines[i].split("#", 1)[0]
                if pattern.search(code):
                    found, start = i + 1, i
                    break
            else:
                return found
        return found

    def error(self, message: str, *keys: str) -> ValueError:
        """A ``ValueError`` "<path>, line N: message" (the line of ``keys``, when it can be found)."""
        line = self.line_of(*keys) if keys else None
        where = f"{self.path}, line {line}" if line else f"{self.path}"
        return ValueError(f"{where}: {message}")

    def check_keys(self, table: dict[str, Any], allowed: set[str], *where: str) -> None:
        """Raise naming the line of the first key of ``table`` not in ``allowed``."""
        for key in table:
            if key not in allowed:
                raise self.error(f"unknown key {key!r}{' in [' + '.'.join(where) + ']' if where else ''}; "
                                 f"expected one of {sorted(allowed)}", *where, key)


def read_toml(path: str | Path) -> TomlDocument:
    """Parse a TOML file; see :class:`TomlDocument`."""
    return TomlDocument(path)


def toml_string(value: str) -> str:
    """``value`` as a TOML basic string (quoted and escaped)."""
    escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'


def toml_key(key: str) -> str:
    """A bare key when TOML allows it, else a quoted one."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else toml_string(key)
