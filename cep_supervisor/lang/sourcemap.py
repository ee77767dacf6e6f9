"""Where each value of a TOML model file stands (line and column), by key path.

`tomllib` parses the file but forgets positions; model errors must name the line and column, so
this scans the text once for table headers and `key = value` pairs (inline tables included) and
records where every value starts. It does not parse values: a key it cannot place falls back to
the nearest enclosing table, and the key path is always printed beside it.
"""

from __future__ import annotations

import re

KeyPath = tuple  # of str | int

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _split_key(text: str) -> list[str]:
    """Split a dotted TOML key (bare or quoted parts)."""
    parts, i, n = [], 0, len(text)
    while i < n:
        ch = text[i]
        if ch in " \t.":
            i += 1
        elif ch in "\"'":
            j = text.find(ch, i + 1)
            j = n if j < 0 else j
            parts.append(text[i + 1 : j])
            i = j + 1
        else:
            m = _BARE_KEY.match(text, i)
            if not m:
                return parts
            parts.append(m.group())
            i = m.end()
    return parts


def _find_outside_strings(line: str, targets: str, start: int = 0) -> int:
    quote = None
    i = start
    while i < len(line):
        ch = line[i]
        if quote:
            if ch == "\\" and quote == '"':
                i += 2
                continue
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in targets:
            return i
        i += 1
    return -1


class SourceMap:
    """Maps key paths of a TOML document to 1-based (line, column) of their values."""

    def __init__(self, text: str):
        self.positions: dict[KeyPath, tuple[int, int]] = {}
        self._scan(text)

    def locate(self, path: KeyPath) -> tuple[int, int] | None:
        """Position of `path`, or of the closest enclosing key that is known."""
        path = tuple(path)
        while path:
            if path in self.positions:
                return self.positions[path]
            path = path[:-1]
        return None

    def _scan(self, text: str) -> None:
        table: KeyPath = ()
        counters: dict[KeyPath, int] = {}
        in_multiline: str | None = None
        for lineno, raw in enumerate(text.splitlines(), start=1):
            if in_multiline:
                if in_multiline in raw:
                    in_multiline = None
                continue
            stripped = raw.strip()
            if not stripped or stripped.startswith("#"):
                continue
            indent = len(raw) - len(raw.lstrip())
            if stripped.startswith("[["):
                end = stripped.find("]]")
                keys = _split_key(stripped[2:end])
                # the array itself: the enclosing arrays at their current element, then its key
                parent = self._resolve(keys[:-1], counters) + tuple(keys[-1:])
                idx = counters.get(parent, -1) + 1
                counters[parent] = idx
                # a new array element forgets the counters of arrays nested under the old one
                for key in [
                    k for k in counters if k[: len(parent)] == parent and len(k) > len(parent)
                ]:
                    del counters[key]
                table = parent + (idx,)
                self.positions.setdefault(table, (lineno, indent + 1))
                self.positions.setdefault(parent, (lineno, indent + 1))
                continue
            if stripped.startswith("["):
                end = _find_outside_strings(stripped, "]")
                keys = _split_key(stripped[1:end])
                table = self._resolve(keys, counters)
                self.positions.setdefault(table, (lineno, indent + 1))
                continue
            eq = _find_outside_strings(raw, "=")
            if eq < 0:
                continue
            key = table + tuple(_split_key(raw[:eq]))
            col = eq + 1
            while col < len(raw) and raw[col] in " \t":
                col += 1
            self.positions[key] = (lineno, col + 1)
            rest = raw[col:]
            for delim in ('"""', "'''"):
                if rest.startswith(delim) and rest.count(delim) == 1:
                    in_multiline = delim
            if rest.startswith("{"):
                self._scan_inline(raw, col, lineno, key)

    def _scan_inline(self, raw: str, start: int, lineno: int, prefix: KeyPath) -> None:
        """Record `k = v` pairs of a one-line inline table `{ ... }`."""
        i = start + 1
        while i < len(raw):
            eq = _find_outside_strings(raw, "=", i)
            if eq < 0:
                return
            keys = _split_key(raw[i:eq].strip(" ,{"))
            col = eq + 1
            while col < len(raw) and raw[col] in " \t":
                col += 1
            self.positions[prefix + tuple(keys)] = (lineno, col + 1)
            nxt = _find_outside_strings(raw, ",}", col)
            if nxt < 0:
                return
            i = nxt + 1

    @staticmethod
    def _resolve(keys: list[str], counters: dict[KeyPath, int]) -> KeyPath:
        """A header's key path, with the current index of every array of tables it passes."""
        path: KeyPath = ()
        for key in keys:
            path = path + (key,)
            if path in counters:
                path = path + (counters[path],)
        return path


def format_path(path: KeyPath) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out
