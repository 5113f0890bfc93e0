"""PDS3 (ODL) labels: attached (at the start of an ``.IMG``) or detached (``.LBL``), parsed into
nested dictionaries.

A label is a sequence of ``KEY = VALUE`` statements, ``OBJECT = NAME ... END_OBJECT`` and
``GROUP = NAME ... END_GROUP`` blocks, ending with ``END``. Values: numbers (with an optional
``<unit>``), quoted strings (may span lines), bare symbols (``LEFT``, ``N/A``, dates), sequences
``(a, b)`` and sets ``{a, b}``. Keys are kept as written (``LRO:XTERM``); look them up with
:meth:`Block.get`, which ignores case. A label that stops before ``END`` (a truncated file) or
leaves a block open is a :class:`LabelError` naming the file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from nacbase.errors import RasterReadError

#: the most label text read from the start of a file looking for ``END``: attached PDS3 labels are
#: a few kB (the LROC cumulative index label is 32 kB), so more than this means no label
MAX_LABEL_BYTES = 4 * 1024 * 1024
#: the first bytes that mark a PDS3 label
PDS3_MAGIC = b"PDS_VERSION_ID"

_END = re.compile(r"^\s*END\s*$", re.MULTILINE | re.IGNORECASE)
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_BARE_STOP = set(" \t\r\n,)}<=")


class LabelError(RasterReadError):
    """A PDS3 label is missing, truncated or malformed (the message names the file)."""


class Block(dict):
    """Statements of one label block. ``blocks`` holds the nested OBJECT/GROUP blocks in order as
    ``(kind, name, Block)``; ``units`` the ``<unit>`` written after a number, by key."""

    def __init__(self) -> None:
        super().__init__()
        self.blocks: list[tuple[str, str, Block]] = []
        self.units: dict[str, str] = {}

    def get(self, key: str, default=None):  # type: ignore[override]
        """The value of ``key`` compared case-insensitively, else ``default``."""
        if key in self:
            return self[key]
        low = key.lower()
        for k, v in self.items():
            if k.lower() == low:
                return v
        return default

    def children(self, name: str) -> list["Block"]:
        """Every nested OBJECT or GROUP called ``name`` (case-insensitive), in label order."""
        low = name.lower()
        return [b for _, n, b in self.blocks if n.lower() == low]

    def child(self, name: str) -> "Block | None":
        found = self.children(name)
        return found[0] if found else None


def is_pds3(path: str | os.PathLike) -> bool:
    """True when the file starts with a PDS3 label (attached label or detached ``.LBL``)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(PDS3_MAGIC) + 8).lstrip().upper().startswith(PDS3_MAGIC)
    except OSError:
        return False


def read_label(path: str | os.PathLike) -> Block:
    """Parse the PDS3 label at the start of ``path`` (the whole label up to ``END``)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(MAX_LABEL_BYTES)
    except OSError as err:
        raise LabelError(f"{p}: cannot read ({err.strerror})") from None
    if not head.lstrip().upper().startswith(PDS3_MAGIC):
        raise LabelError(f"{p}: not a PDS3 label (does not start with PDS_VERSION_ID)")
    text = head.decode("latin-1")
    end = _END.search(text)
    if end is None:
        raise LabelError(f"{p}: truncated PDS3 label (no END statement in the first "
                         f"{len(head)} bytes); re-download the product")
    return parse_label(text[:end.start()], p)


def parse_label(text: str, path: Path | str = "<label>") -> Block:
    """Parse label ``text`` (without the final ``END``) into a :class:`Block` tree."""
    parser = _Parser(_strip_comments(text, path), path)
    return parser.parse()


def _strip_comments(text: str, path) -> str:
    out, pos = [], 0
    while True:
        start = text.find("/*", pos)
        if start < 0:
            out.append(text[pos:])
            return "".join(out)
        # a "/*" inside a quoted string is text, not a comment
        if text.count('"', 0, start) % 2 == 1:
            close = text.find('"', start)
            out.append(text[pos:close + 1 if close >= 0 else len(text)])
            pos = close + 1 if close >= 0 else len(text)
            continue
        stop = text.find("*/", start + 2)
        if stop < 0:
            raise LabelError(f"{path}: truncated PDS3 label (unclosed comment)")
        out.append(text[pos:start])
        pos = stop + 2


class _Parser:
    def __init__(self, text: str, path) -> None:
        self.text, self.pos, self.path = text, 0, path

    def fail(self, problem: str) -> LabelError:
        line = self.text.count("\n", 0, self.pos) + 1
        return LabelError(f"{self.path}: malformed PDS3 label at line {line} ({problem})")

    def parse(self) -> Block:
        root = Block()
        stack: list[tuple[str, str, Block]] = [("ROOT", "", root)]
        while True:
            self.skip_space()
            if self.pos >= len(self.text):
                break
            key = self.bare("a keyword")
            self.skip_space()
            upper = key.upper()
            if upper in ("END_OBJECT", "END_GROUP"):
                if self.peek() == "=":
                    self.pos += 1
                    self.skip_space()
                    self.bare("a block name")
                kind = upper[4:]
                if len(stack) == 1 or stack[-1][0] != kind:
                    raise self.fail(f"{key} without a matching {kind}")
                stack.pop()
                continue
            if self.peek() != "=":
                raise self.fail(f"expected '=' after {key}")
            self.pos += 1
            value, unit = self.value()
            if upper in ("OBJECT", "GROUP"):
                block = Block()
                stack[-1][2].blocks.append((upper, str(value), block))
                stack.append((upper, str(value), block))
                continue
            stack[-1][2][key] = value
            if unit:
                stack[-1][2].units[key] = unit
        if len(stack) > 1:
            raise LabelError(f"{self.path}: truncated PDS3 label ({stack[-1][0]} {stack[-1][1]} is never closed)")
        return root

    def peek(self) -> str:
        return self.text[self.pos] if self.pos < len(self.text) else ""

    def skip_space(self) -> None:
        while self.pos < len(self.text) and self.text[self.pos].isspace():
            self.pos += 1

    def bare(self, what: str) -> str:
        start = self.pos
        while self.pos < len(self.text) and self.text[self.pos] not in _BARE_STOP:
            self.pos += 1
        if self.pos == start:
            raise self.fail(f"expected {what}")
        return self.text[start:self.pos]

    def value(self):
        """One value and its unit (or None)."""
        self.skip_space()
        c = self.peek()
        if c in ("(", "{"):
            return self.sequence(")" if c == "(" else "}"), None
        if c in ('"', "'"):
            end = self.text.find(c, self.pos + 1)
            if end < 0:
                raise LabelError(f"{self.path}: truncated PDS3 label (unclosed quoted string)")
            raw = self.text[self.pos + 1:end]
            self.pos = end + 1
            return " ".join(raw.split()), self.unit()
        token = self.bare("a value")
        return _scalar(token), self.unit()

    def unit(self) -> str | None:
        save = self.pos
        self.skip_space()
        if self.peek() == "<":
            end = self.text.find(">", self.pos)
            if end < 0:
                raise self.fail("unclosed <unit>")
            unit = self.text[self.pos + 1:end].strip()
            self.pos = end + 1
            return unit
        self.pos = save
        return None

    def sequence(self, close: str) -> list:
        self.pos += 1
        items = []
        while True:
            self.skip_space()
            if self.pos >= len(self.text):
                raise LabelError(f"{self.path}: truncated PDS3 label (unclosed sequence)")
            if self.peek() == close:
                self.pos += 1
                return items
            if self.peek() == ",":
                self.pos += 1
                continue
            items.append(self.value()[0])


def _scalar(token: str):
    if _NUMBER.match(token):
        try:
            return int(token) if re.fullmatch(r"[+-]?\d+", token) else float(token)
        except ValueError:
            return token
    return token
