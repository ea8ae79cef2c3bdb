"""A reader for the YAML subset deploy/docker-compose.yml is written in (PyYAML is no dependency).

Block mappings and sequences by indentation, flow sequences of scalars, quoted and plain
scalars, comments. No anchors, aliases, flow mappings, multi-line strings or documents: the
compose file is kept inside this subset on purpose, and the test cross-checks with PyYAML where
it is installed.
"""

from __future__ import annotations

import json
import re


def _strip_comment(line: str) -> str:
    out, quote = [], None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            break
        out.append(ch)
    return "".join(out).rstrip()


def scalar(text: str):
    t = text.strip()
    if t.startswith("["):
        if not t.endswith("]"):
            raise ValueError(f"unclosed flow sequence: {text!r}")
        inner = t[1:-1].strip()
        return [] if not inner else [scalar(x) for x in re.findall(r'"(?:[^"\\]|\\.)*"|\'[^\']*\'|[^,]+', inner)]
    if t.startswith('"'):
        return json.loads(t)
    if t.startswith("'"):
        return t[1:-1].replace("''", "'")
    if t in ("true", "false"):
        return t == "true"
    if t in ("null", "~", ""):
        return None
    if re.fullmatch(r"-?\d+", t):
        return int(t)
    if t.startswith(("{", "&", "*", "|", ">")):
        raise ValueError(f"outside the supported YAML subset: {text!r}")
    return t


def loads(text: str):
    lines = [(len(raw) - len(raw.lstrip(" ")), raw.strip()) for raw in
             (_strip_comment(x) for x in text.splitlines()) if raw.strip()]
    value, pos = _block(lines, 0, lines[0][0] if lines else 0)
    if pos != len(lines):
        raise ValueError(f"unexpected indentation at: {lines[pos][1]!r}")
    return value


def _block(lines, pos, indent):
    if lines[pos][1].startswith("- ") or lines[pos][1] == "-":
        return _seq(lines, pos, indent)
    return _map(lines, pos, indent)


def _map(lines, pos, indent, first: str | None = None):
    out: dict = {}
    while pos < len(lines) or first is not None:
        if first is not None:
            text, first = first, None
        else:
            ind, text = lines[pos]
            if ind < indent:
                break
            if ind > indent:
                raise ValueError(f"unexpected indentation at: {text!r}")
            pos += 1
        key, sep, rest = text.partition(":")
        if not sep or (rest and not rest.startswith(" ")):
            raise ValueError(f"not a 'key: value' line: {text!r}")
        key = scalar(key)
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        if rest.strip():
            out[key] = scalar(rest)
        elif pos < len(lines) and lines[pos][0] > indent:
            out[key], pos = _block(lines, pos, lines[pos][0])
        elif pos < len(lines) and lines[pos][0] == indent and lines[pos][1].startswith("- "):
            out[key], pos = _seq(lines, pos, indent)  # a sequence may sit at its key's indentation
        else:
            out[key] = None
    return out, pos


def _seq(lines, pos, indent):
    out = []
    while pos < len(lines):
        ind, text = lines[pos]
        if ind != indent or not text.startswith("-"):
            break
        pos += 1
        item = text[1:].strip()
        if not item:
            value, pos = _block(lines, pos, lines[pos][0])
        elif re.match(r"^[^\"'\[][^:]*:( |$)", item):
            # "- key: value" starts a mapping whose further keys are indented under 'key'
            value, pos = _map(lines, pos, indent + 2, first=item)
        else:
            value = scalar(item)
        out.append(value)
    return out, pos
