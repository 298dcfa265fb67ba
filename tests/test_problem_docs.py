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


def _doc_blocks() -> list[str]:
    text = DOC.read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 2, "docs/problem_files.md should hold two ```toml blocks: the paper's arm, a URDF arm"
    return blocks


def _doc_block() -> str:
    return _doc_blocks()[0]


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


INSTEAD = re.compile(r"#\s*instead of ([A-Za-z_]+)")


def _uncommented(block: str, files: dict[str, str] | None = None) -> str:
    """The block with its commented-out keys switched on.

    A key commented ``instead of X`` replaces the key X (``urdf`` for ``robot``); the keys in
    ``files`` (names of files that must exist) get those values.
    """
    lines = block.splitlines()
    dropped = {m.group(1) for line in lines if (m := INSTEAD.search(line))}
    out = []
    for line in lines:
        key = KEY_LINE.match(line)
        if key and not key.group(1) and key.group(2) in dropped:
            continue
        line = re.sub(r"^#\s*(?=[A-Za-z_][A-Za-z0-9_]*\s*=)", "", line)
        key = KEY_LINE.match(line)
        if key and files and key.group(2) in files:
            line = f'{key.group(2)} = "{files[key.group(2)]}"'
        out.append(line)
    return "\n".join(out)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Existing files for the URDF block's file keys: the Panda's URDF, and an MJCF that MuJoCo wrote of it."""
    import mujoco

    from mpcarm.model.robots import ROBOTS, robot_urdf
    from mpcarm.simulation.mujoco_plant import MujocoPlant

    mjcf = tmp_path_factory.mktemp("doc") / "panda.xml"  # MuJoCo's own MJCF of the Panda's URDF
    spec = mujoco.MjSpec.from_string(MujocoPlant(robot_urdf("panda"), 0.01, 1,
                                                 locked_joints=dict(ROBOTS["panda"].locked_joints)).xml)
    spec.compile()
    mjcf.write_text(spec.to_xml())
    return {"urdf": str(robot_urdf("panda")), "mjcf": str(mjcf)}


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


def test_the_urdf_block_loads_as_it_stands_and_with_its_alternatives(files) -> None:
    block = _doc_blocks()[1]
    plain = problem_from_dict(tomllib.loads(block), source="doc", base_dir=ROOT / "problems")
    assert plain.robot is not None and plain.robot.robot == "panda" and plain.simulation.plant == "mujoco"
    assert plain.robot.base_model.nq == 7 and len(plain.path.segments) == 2
    alt = problem_from_dict(tomllib.loads(_uncommented(block, files)), source="doc", base_dir=ROOT / "problems")
    assert alt.robot.robot is None and alt.robot.urdf == plain.robot.urdf and alt.simulation.mjcf is not None


def _accepted(monkeypatch, files) -> set[str]:
    paper, urdf = _doc_blocks()
    return (_parser_keys(monkeypatch, tomllib.loads(_uncommented(paper)))
            | _parser_keys(monkeypatch, tomllib.loads(urdf))
            | _parser_keys(monkeypatch, tomllib.loads(_uncommented(urdf, files))))


def _documented() -> set[str]:
    return set().union(*(_doc_keys(b) for b in _doc_blocks()))


def test_the_doc_lists_every_key_the_parser_accepts(monkeypatch: pytest.MonkeyPatch, files) -> None:
    accepted = _accepted(monkeypatch, files)
    # the parser read keys of every table: the segments of both kinds, the soft groups, both arms
    assert {"path.segments.via", "path.segments.to", "limits.soft.du", "mpc.time_budget", "arm.robot", "arm.urdf",
            "path.segments.rpy", "simulation.mjcf"} <= accepted
    missing = sorted(accepted - _documented())
    assert not missing, f"keys the parser accepts but docs/problem_files.md does not list: {missing}"


def test_the_doc_lists_no_key_the_parser_rejects(monkeypatch: pytest.MonkeyPatch, files) -> None:
    extra = sorted(_documented() - _accepted(monkeypatch, files))
    assert not extra, f"keys docs/problem_files.md lists but the parser does not read: {extra}"
