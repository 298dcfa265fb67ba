"""docs/problem_files.md lists every key the problem-file parser accepts, and only those.

The keys the parser accepts are observed, not copied: every key :mod:`mpcarm.problem` reads goes
through ``_Table.get`` (the unknown-key check rejects any other), so recording those calls while it
parses a document that has every kind of table (a line and an arc segment) gives the schema as
the code expresses it.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from mpcarm import problem as problem_mod
from mpcarm.problem import problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "problem_files.md"
KEY_LINE = re.compile(r"^\s*(#\s*)?([A-Za-z_][A-Za-z0-9_]*)\s*=")


def _doc_block() -> str:
    text = DOC.read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1, "docs/problem_files.md should hold one ```toml block, the schema"
    return blocks[0]


def _doc_keys(block: str) -> set[str]:
    """Dotted keys of the block, commented-out ones included (``# du_max = 0.5``)."""
    keys, table = set(), ""
    for line in block.splitlines():
        header = re.match(r"^\s*\[\[?([A-Za-z0-9_.]+)\]\]?", line)
        if header:
            table = header.group(1)
            keys |= {".".join(table.split(".")[: i + 1]) for i in range(len(table.split(".")))}
            continue
        m = KEY_LINE.match(line)
        if m:
            keys.add(f"{table}.{m.group(2)}" if table else m.group(2))
    return keys


def _uncommented(block: str) -> str:
    """The block with its commented-out keys switched on."""
    return "\n".join(re.sub(r"^#\s*(?=[A-Za-z_][A-Za-z0-9_]*\s*=)", "", line) for line in block.splitlines())


def _parser_keys(monkeypatch: pytest.MonkeyPatch, data: dict) -> set[str]:
    """The dotted keys problem_from_dict reads while it parses ``data``."""
    seen: set[str] = set()
    real_get = problem_mod._Table.get

    def get(self, name, default=problem_mod._MISSING):  # noqa: ANN001, ANN202
        table = re.sub(r"\[\d+\]", "", self.key)
        seen.add(f"{table}.{name}" if table else name)
        return real_get(self, name, default)

    monkeypatch.setattr(problem_mod._Table, "get", get)
    problem_from_dict(data, source="doc", base_dir=ROOT / "problems")
    return seen


def test_the_doc_block_loads_as_it_stands_and_with_every_optional_key() -> None:
    block = _doc_block()
    for text in (block, _uncommented(block)):
        p = problem_from_dict(tomllib.loads(text), source="doc", base_dir=ROOT / "problems")
        assert p.name == "paper_demo"
    full = problem_from_dict(tomllib.loads(_uncommented(block)), base_dir=ROOT / "problems")
    assert full.time_budget is not None and full.limits.du_max is not None and full.limits.q_min is not None


def test_the_doc_lists_every_key_the_parser_accepts(monkeypatch: pytest.MonkeyPatch) -> None:
    block = _doc_block()
    accepted = _parser_keys(monkeypatch, tomllib.loads(_uncommented(block)))
    # the parser read keys of every table: the segments of both kinds, the soft groups
    assert {"path.segments.via", "path.segments.to", "limits.soft.du", "mpc.time_budget"} <= accepted
    missing = sorted(accepted - _doc_keys(block))
    assert not missing, f"keys the parser accepts but docs/problem_files.md does not list: {missing}"


def test_the_doc_lists_no_key_the_parser_rejects(monkeypatch: pytest.MonkeyPatch) -> None:
    block = _doc_block()
    accepted = _parser_keys(monkeypatch, tomllib.loads(_uncommented(block)))
    extra = sorted(_doc_keys(block) - accepted)
    assert not extra, f"keys docs/problem_files.md lists but the parser does not read: {extra}"
