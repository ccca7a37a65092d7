"""A strict, bounded YAML reader for configuration files.

PyYAML's ``safe_load`` is the wrong tool for a file an operator (or an attacker) writes: the last
of two duplicate keys silently wins, ``yes``/``on`` are booleans and ``2024-01-01`` a date
(YAML 1.1), a deeply nested document overflows the recursive composer (``RecursionError``), an
alias "bomb" expands exponentially, and a FIFO or a device given as the path blocks ``open()``.

:func:`read_config_file` and :func:`parse_yaml` close each of those:

- The path must name a regular file (checked with ``stat`` before it is opened, then again with
  ``fstat`` on a descriptor opened ``O_NONBLOCK``), at most :data:`MAX_FILE_BYTES` long, UTF-8
  and free of NUL bytes.
- Scalars resolve by the YAML 1.2 core schema: only ``true``/``false`` (any case style the
  schema allows) are booleans, ``~``/``null``/empty are null, numbers are decimal, ``0o``/``0x``
  integers and decimal floats (``1.5e1`` included); everything else is a string. Quoted scalars
  are always strings. No timestamps, no sexagesimal numbers, no merge keys.
- Mapping keys must be strings and unique. Only the core tags (``!!str``, ``!!int``,
  ``!!float``, ``!!bool``, ``!!null``, ``!!seq``, ``!!map``) are allowed.
- Nesting is limited to :data:`MAX_DEPTH` levels, aliases to :data:`MAX_ALIASES`, and the
  document with every alias expanded to :data:`MAX_NODES` nodes; a recursive alias is refused.

Every problem is reported as one line ``"yaml.path: message (line N)"``; nothing here ever
``repr()``s a parsed structure.
"""

from __future__ import annotations

import errno
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.events import AliasEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode
from yaml.parser import Parser
from yaml.reader import Reader
from yaml.resolver import BaseResolver
from yaml.scanner import Scanner

#: Largest config file read, in bytes (the shipped one is ~12 kB; PyYAML parses ~50 kB/s on a
#: loaded 2-core machine, so this bounds the time a hostile file can cost to seconds).
MAX_FILE_BYTES = 256 << 10
#: Deepest nesting of mappings and sequences (the schema needs 4).
MAX_DEPTH = 32
#: Most alias references (``*name``) in one document.
MAX_ALIASES = 256
#: Most nodes in the document, as written and with every alias expanded (the schema's longest
#: lists, 1024 set-point steps and two 256-point profiles, need ~5000).
MAX_NODES = 10_000
#: Longest integer literal, in digits (CPython refuses to parse more than 4300).
MAX_INT_DIGITS = 400

_TAG = "tag:yaml.org,2002:"
STR, INT, FLOAT, BOOL, NULL, SEQ, MAP = (
    _TAG + k for k in ("str", "int", "float", "bool", "null", "seq", "map")
)

_BOOL_RE = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
_NULL_RE = re.compile(r"^(?:~|null|Null|NULL|)$")
_INT_RE = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT_RE = re.compile(
    r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
    r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
)


class StrictYamlError(Exception):
    """One problem of a YAML file, as a ``"yaml.path: message"`` line."""

    def __init__(self, line: str) -> None:
        self.line = line
        super().__init__(line)


class _CoreResolver(BaseResolver):
    """The YAML 1.2 core schema's implicit tags (PyYAML's default is YAML 1.1)."""


_CoreResolver.yaml_implicit_resolvers = {}
_CoreResolver.add_implicit_resolver(BOOL, _BOOL_RE, list("tTfF"))
_CoreResolver.add_implicit_resolver(NULL, _NULL_RE, ["~", "n", "N", ""])
_CoreResolver.add_implicit_resolver(INT, _INT_RE, list("-+0123456789"))
_CoreResolver.add_implicit_resolver(FLOAT, _FLOAT_RE, list("-+.0123456789"))


def _label(index: Any) -> str | int:
    if isinstance(index, ScalarNode):
        return str(index.value)[:60]
    if isinstance(index, int):
        return index
    return "?"


def format_path(parts: list[str | int] | tuple[str | int, ...]) -> str:
    """``["controller", "gains", 0]`` -> ``"controller.gains[0]"``; empty -> ``"(top level)"``."""
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + part
    return out or "(top level)"


def _where(node_or_mark: Any) -> str:
    mark = getattr(node_or_mark, "start_mark", node_or_mark)
    if mark is None or getattr(mark, "line", None) is None:
        return ""
    return f" (line {mark.line + 1}, column {mark.column + 1})"


class _StrictComposer(Composer, _CoreResolver):
    """PyYAML's composer with depth, alias and path tracking; the parser comes from a subclass
    (libyaml's, or PyYAML's pure-Python one)."""

    def __init__(self) -> None:
        Composer.__init__(self)
        _CoreResolver.__init__(self)
        self.path: list[str | int] = []
        self.aliases = 0
        self.nodes = 0

    def _next_event(self) -> Any:
        parser: Any = self  # the parser half comes from the subclass
        return parser.peek_event()

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        """Compose one node, refusing too deep a nesting or too many aliases."""
        if parent is not None:  # the document root has no path component
            self.path.append(_label(index) if index is not None else "?")
        try:
            if len(self.path) > MAX_DEPTH:
                raise StrictYamlError(
                    f"{format_path(self.path[:MAX_DEPTH])}: nested deeper than {MAX_DEPTH} "
                    f"levels{_where(self._next_event())}"
                )
            self.nodes += 1
            if self.nodes > MAX_NODES:
                raise StrictYamlError(
                    f"{format_path(self.path)}: the document has more than {MAX_NODES} nodes"
                    f"{_where(self._next_event())}"
                )
            parser: Any = self
            if parser.check_event(AliasEvent):
                self.aliases += 1
                if self.aliases > MAX_ALIASES:
                    raise StrictYamlError(
                        f"{format_path(self.path)}: more than {MAX_ALIASES} aliases"
                        f"{_where(self._next_event())}"
                    )
            node: Node | None = super().compose_node(parent, index)
            return node
        finally:
            if parent is not None:
                self.path.pop()


class _PyStrictComposer(_StrictComposer, Reader, Scanner, Parser):
    """The strict composer over PyYAML's pure-Python reader, scanner and parser."""

    def __init__(self, text: str) -> None:
        Reader.__init__(self, text)
        Scanner.__init__(self)
        Parser.__init__(self)
        _StrictComposer.__init__(self)


_COMPOSERS: dict[bool, Any] = {False: _PyStrictComposer}
if yaml.__with_libyaml__:
    from yaml._yaml import CParser

    class _CStrictComposer(_StrictComposer, CParser):
        """The strict composer over libyaml's parser (~5x faster; the composer stays the
        depth-checked Python one)."""

        def __init__(self, text: str) -> None:
            CParser.__init__(self, text)
            _StrictComposer.__init__(self)

    _COMPOSERS[True] = _CStrictComposer

#: True when libyaml parses (PyYAML's wheels bundle it); the pure-Python parser otherwise.
HAVE_LIBYAML = True in _COMPOSERS


@dataclass
class _Budget:
    nodes: int = 0
    alias_path: str | None = None


def _scalar(node: ScalarNode, path: list[str | int]) -> Any:
    tag, value = node.tag, node.value
    where = format_path(path)
    if tag == STR:
        return value
    if tag == NULL:
        if not _NULL_RE.match(value):
            raise StrictYamlError(f"{where}: !!null with a value{_where(node)}")
        return None
    if tag == BOOL:
        if not _BOOL_RE.match(value):
            raise StrictYamlError(f"{where}: not a boolean (use true or false){_where(node)}")
        return value.lower() == "true"
    if tag == INT:
        if not _INT_RE.match(value):
            raise StrictYamlError(f"{where}: not an integer{_where(node)}")
        if len(value) > MAX_INT_DIGITS:
            raise StrictYamlError(
                f"{where}: integer longer than {MAX_INT_DIGITS} digits{_where(node)}"
            )
        if value.startswith("0o"):
            return int(value[2:], 8)
        if value.startswith("0x"):
            return int(value[2:], 16)
        return int(value, 10)
    if tag == FLOAT:
        if _INT_RE.match(value) and not value.startswith(("0o", "0x")):
            if len(value) > MAX_INT_DIGITS:
                raise StrictYamlError(
                    f"{where}: number longer than {MAX_INT_DIGITS} digits{_where(node)}"
                )
            return float(int(value, 10))
        if not _FLOAT_RE.match(value):
            raise StrictYamlError(f"{where}: not a number{_where(node)}")
        low = value.lower()
        if low.endswith(".nan"):
            return float("nan")
        if low.endswith(".inf"):
            return float("-inf") if low.startswith("-") else float("inf")
        return float(value)
    raise StrictYamlError(f"{where}: tag {_short_tag(tag)} is not allowed{_where(node)}")


def _short_tag(tag: str) -> str:
    shown = "!!" + tag[len(_TAG) :] if tag.startswith(_TAG) else tag
    return shown[:60]


def _construct(
    node: Node, path: list[str | int], ancestors: set[int], seen: set[int], budget: _Budget
) -> Any:
    """Plain Python data of ``node``: dict, list, str, int, float, bool or None."""
    budget.nodes += 1
    outer = False
    if id(node) in seen and budget.alias_path is None:
        budget.alias_path, outer = format_path(path), True
    seen.add(id(node))
    try:
        if budget.nodes > MAX_NODES:
            if budget.alias_path is None:
                raise StrictYamlError(
                    f"{format_path(path)}: the document has more than {MAX_NODES} nodes"
                    f"{_where(node)}"
                )
            raise StrictYamlError(
                f"{budget.alias_path}: this alias expands the document past {MAX_NODES} nodes "
                f"(an alias bomb?){_where(node)}"
            )
        if len(path) > MAX_DEPTH:
            raise StrictYamlError(
                f"{format_path(path[:MAX_DEPTH])}: nested deeper than {MAX_DEPTH} levels once "
                f"its aliases are expanded{_where(node)}"
            )
        if isinstance(node, ScalarNode):
            return _scalar(node, path)
        if id(node) in ancestors:
            raise StrictYamlError(f"{format_path(path)}: a recursive alias{_where(node)}")
        ancestors.add(id(node))
        try:
            if isinstance(node, SequenceNode):
                if node.tag != SEQ:
                    raise StrictYamlError(
                        f"{format_path(path)}: tag {_short_tag(node.tag)} is not allowed"
                        f"{_where(node)}"
                    )
                out_list: list[Any] = []
                for i, child in enumerate(node.value):
                    path.append(i)
                    try:
                        out_list.append(_construct(child, path, ancestors, seen, budget))
                    finally:
                        path.pop()
                return out_list
            if isinstance(node, MappingNode):
                return _mapping(node, path, ancestors, seen, budget)
            raise StrictYamlError(f"{format_path(path)}: unsupported YAML node{_where(node)}")
        finally:
            ancestors.discard(id(node))
    finally:
        if outer:
            budget.alias_path = None


def _mapping(
    node: MappingNode, path: list[str | int], ancestors: set[int], seen: set[int], budget: _Budget
) -> dict[str, Any]:
    if node.tag != MAP:
        raise StrictYamlError(
            f"{format_path(path)}: tag {_short_tag(node.tag)} is not allowed{_where(node)}"
        )
    out: dict[str, Any] = {}
    first_line: dict[str, int] = {}
    for key_node, value_node in node.value:
        if not isinstance(key_node, ScalarNode) or key_node.tag != STR:
            kind = {INT: "an integer", FLOAT: "a number", BOOL: "a boolean", NULL: "null"}.get(
                key_node.tag, "not a plain string"
            )
            raise StrictYamlError(
                f"{format_path(path)}: keys must be strings (found a key that is {kind})"
                f"{_where(key_node)}"
            )
        key = key_node.value
        if key == "<<" and not key_node.style:  # plain (libyaml: "", PyYAML: None)
            raise StrictYamlError(
                f"{format_path([*path, key])}: YAML merge keys are not supported; write the keys "
                f"out{_where(key_node)}"
            )
        line = key_node.start_mark.line + 1
        if key in out:
            raise StrictYamlError(
                f"{format_path([*path, key[:60]])}: duplicate key (line {line}; first at line "
                f"{first_line[key]})"
            )
        first_line[key] = line
        path.append(key[:60])
        try:
            budget.nodes += 1
            out[key] = _construct(value_node, path, ancestors, seen, budget)
        finally:
            path.pop()
    return out


def _line_col(text: str, index: int) -> tuple[int, int]:
    line = text.count("\n", 0, index) + 1
    col = index - (text.rfind("\n", 0, index) + 1) + 1
    return line, col


def parse_yaml(text: str, source: str, *, libyaml: bool | None = None) -> Any:
    """Parse one YAML document strictly into plain data (dict, list, str, int, float, bool, None).

    Args:
        text: the document.
        source: how to name the document in a message that has no YAML path (its file name).
        libyaml: parse with libyaml (True) or PyYAML's pure-Python parser (False); None: libyaml
            when available. Both give the same data and the same problems.

    Raises:
        StrictYamlError: the first problem, as one ``"yaml.path: message"`` line.
    """
    nul = text.find("\x00")
    if nul >= 0:
        line, col = _line_col(text, nul)
        raise StrictYamlError(
            f"{source}: NUL byte at line {line}, column {col} (a binary file, not YAML text)"
        )
    use_c = HAVE_LIBYAML if libyaml is None else libyaml
    if use_c and not HAVE_LIBYAML:
        raise StrictYamlError(f"{source}: libyaml is not available")
    loader: Any = None
    try:
        try:
            loader = _COMPOSERS[use_c](text)
            node = loader.get_single_node()
        except yaml.reader.ReaderError as e:
            line, col = _line_col(text, e.position)
            raise StrictYamlError(
                f"{source}: character #x{e.character if isinstance(e.character, int) else 0:04X} "
                f"at line {line}, column {col} is not allowed in YAML"
            ) from e
        except yaml.MarkedYAMLError as e:
            mark = e.problem_mark or e.context_mark
            problem = " ".join(str(e.problem or e.context or "invalid YAML").split())
            at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            raise StrictYamlError(f"{source}: YAML syntax error{at}: {problem[:200]}") from e
        except yaml.YAMLError as e:
            raise StrictYamlError(f"{source}: YAML error: {' '.join(str(e).split())[:200]}") from e
        except RecursionError as e:  # pragma: no cover - the depth limit comes first
            raise StrictYamlError(f"{source}: nested too deeply") from e
    finally:
        if loader is not None:
            loader.dispose()
    if node is None:
        return None
    return _construct(node, [], set(), set(), _Budget())


_KINDS = (
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISDIR, "a directory"),
)


def _kind(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _os_problem(file: Path, e: OSError, what: str) -> str:
    reasons = {
        errno.ENOENT: "no such file",
        errno.ELOOP: "a symlink loop (too many levels of symbolic links)",
        errno.EACCES: "permission denied",
        errno.EPERM: "permission denied",
        errno.ENOTDIR: "a component of the path is not a directory",
        errno.ENAMETOOLONG: "path too long",
    }
    if e.errno == errno.ENOENT and file.is_symlink():
        return f"{file}: a dangling symlink (its target does not exist)"
    return f"{file}: {reasons.get(e.errno or 0, f'cannot read ({e.strerror})')}"


def read_regular_file(file: Path, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of ``file``, refusing anything but a regular file of at most ``max_bytes``.

    A FIFO, device, socket or directory is refused from ``stat`` without being opened, so the
    call never blocks; the descriptor is opened ``O_NONBLOCK`` and checked again with ``fstat``
    in case the path was swapped in between.

    Raises:
        StrictYamlError: one ``"<file>: reason"`` line.
    """
    try:
        st = os.stat(file)
    except OSError as e:
        raise StrictYamlError(_os_problem(file, e, what)) from e
    except ValueError as e:  # an embedded NUL in the path
        raise StrictYamlError(f"{str(file)[:200]!r}: not a valid path ({e})") from e
    if not stat.S_ISREG(st.st_mode):
        raise StrictYamlError(f"{file}: is {_kind(st.st_mode)}, not a regular {what}")
    if st.st_size > max_bytes:
        raise StrictYamlError(f"{file}: {st.st_size} bytes, larger than the {max_bytes} allowed")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    flags |= getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(file, flags)
    except OSError as e:
        raise StrictYamlError(_os_problem(file, e, what)) from e
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise StrictYamlError(f"{file}: is {_kind(st.st_mode)}, not a regular {what}")
        chunks: list[bytes] = []
        total = 0
        while total <= max_bytes:
            chunk = os.read(fd, min(1 << 16, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as e:
        raise StrictYamlError(_os_problem(file, e, what)) from e
    finally:
        os.close(fd)
    if total > max_bytes:
        raise StrictYamlError(f"{file}: larger than the {max_bytes} bytes allowed")
    return b"".join(chunks)


def read_config_file(file: Path) -> Any:
    """Read and strictly parse the YAML config ``file`` (see the module docstring).

    Raises:
        StrictYamlError: the first problem, as one line.
    """
    data = read_regular_file(file, MAX_FILE_BYTES, "config file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        good = data[: e.start].decode("utf-8", errors="replace")
        line, col = _line_col(good, len(good))
        raise StrictYamlError(
            f"{file}: not UTF-8 text (byte 0x{data[e.start]:02X} at line {line}, column {col})"
        ) from e
    return parse_yaml(text, str(file))


__all__ = [
    "HAVE_LIBYAML",
    "MAX_ALIASES",
    "MAX_DEPTH",
    "MAX_FILE_BYTES",
    "MAX_NODES",
    "StrictYamlError",
    "format_path",
    "parse_yaml",
    "read_config_file",
    "read_regular_file",
]
