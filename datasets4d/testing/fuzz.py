"""Deterministic mutations of real input files, for the fuzz tests of the source parsers.

Every mutation is drawn from the ``random.Random`` it is given (so a case seeded alike
repeats exactly) and comes with a one-line description of what was done, for the report.
"""

from __future__ import annotations

import json
import random
from pathlib import Path


def mutate_bytes(data: bytes, rng: random.Random, cheap: bool = False) -> tuple[bytes, str]:
    """One byte-level mutation; `cheap` keeps the file short (for inputs that are slow to decode whole)."""
    ops = ["truncate", "header"] if cheap else ["truncate", "flip", "flip", "zero", "dup", "header", "empty"]
    op = rng.choice(ops)
    n = len(data)
    if op == "truncate":
        cut = int(n * (rng.uniform(0.01, 0.3) if cheap else rng.uniform(0.0, 0.98)))
        return data[:cut], f"truncate to {cut}/{n} bytes"
    if op == "empty":
        return b"", "empty file"
    buf = bytearray(data)
    if op in ("flip", "header"):
        k = rng.choice([1, 8, 64, 512])
        hi = min(n, 1024) if op == "header" else n
        for _ in range(k):
            i = rng.randrange(hi)
            buf[i] ^= 1 << rng.randrange(8)
        return bytes(buf), f"{k} bit flips in the first {hi} bytes" if op == "header" else f"{k} bit flips"
    if op == "zero":
        size, at = rng.choice([16, 256, 4096]), rng.randrange(n)
        buf[at : at + size] = bytes(len(buf[at : at + size]))
        return bytes(buf), f"zero {size} bytes at {at}"
    size, src, dst = rng.choice([64, 1024, 8192]), rng.randrange(n), rng.randrange(n)
    return bytes(buf[:dst] + buf[src : src + size] + buf[dst:]), f"duplicate {size} bytes from {src} at {dst}"


def mutate_text(text: str, rng: random.Random) -> tuple[str, str]:
    """One line/token-level mutation of a whitespace-separated text file (pose.txt)."""
    lines = text.splitlines()
    op = rng.choice(["drop_line", "dup_line", "cut_line", "token", "extra", "swap", "blank"])
    i = rng.randrange(len(lines))
    if op == "drop_line":
        del lines[i]
    elif op == "dup_line":
        lines.insert(i, lines[i])
    elif op == "cut_line":
        lines[i] = lines[i][: rng.randrange(len(lines[i]) + 1)]
    elif op in ("token", "extra"):
        toks = lines[i].split()
        bad = rng.choice(["nan", "inf", "-1e400", "abc", "0", "1e308", "--", "0x1F"])
        if op == "token" and toks:
            toks[rng.randrange(len(toks))] = bad
        else:
            toks.append(bad)
        lines[i] = " ".join(toks)
    elif op == "swap":
        j = rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    else:
        lines[i] = ""
    return "\n".join(lines) + "\n", f"{op} at line {i}"


def mutate_json(text: str, rng: random.Random) -> tuple[str, str]:
    """Break a JSON document: truncate it, or delete/replace a random key deep inside."""
    if rng.random() < 0.25:
        cut = rng.randrange(len(text))
        return text[:cut], f"truncate JSON at {cut}"
    doc = json.loads(text)
    path, node = [], doc
    while isinstance(node, (dict, list)) and node and (not path or rng.random() < 0.6):
        key = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
        parent, path = node, path + [key]
        node = node[key]
    if not path:
        return "[]", "replace the document with []"
    value = rng.choice([None, "", -1, 0, "x", [], {}, 1e308, True, [1, 2, 3]])
    if isinstance(parent, dict) and rng.random() < 0.4:
        del parent[path[-1]]
        what = f"delete {'/'.join(map(str, path))}"
    else:
        parent[path[-1]] = value
        what = f"set {'/'.join(map(str, path))} = {value!r}"
    return json.dumps(doc), what


def mutate_file(path: Path, rng: random.Random, cheap: bool = False) -> str:
    """Mutate a file in place by its kind (JSON, text, or bytes); returns "name: what was done"."""
    if path.suffix == ".json":
        text, what = mutate_json(path.read_text(), rng)
        path.write_text(text)
    elif path.suffix in (".txt", ".yaml") and rng.random() < 0.7:
        text, what = mutate_text(path.read_text(), rng)
        path.write_text(text)
    else:
        data, what = mutate_bytes(path.read_bytes(), rng, cheap)
        path.write_bytes(data)
    return f"{path.name}: {what}"
