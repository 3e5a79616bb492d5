"""The file format's errors are the product: every malformed tree gets its exact message."""

from __future__ import annotations

import random
import string
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from funnels.behaviours.cli import main
from funnels.behaviours.errors import TreeError
from funnels.behaviours.loader import load_tree, validate_tree
from funnels.behaviours.source import MAX_FILE_BYTES, parse_yaml

BAD = Path(__file__).parent / "bad_trees"
GOOD = Path(__file__).parent / "good_trees"


def _expected() -> dict[str, list[str]]:
    cases: dict[str, list[str]] = {}
    current = None
    for line in (BAD / "expected.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        if line.startswith("    "):
            cases[current].append(line.strip())  # type: ignore[index]
        else:
            current = line.strip()
            cases[current] = []
    return cases


EXPECTED = _expected()


def test_corpus_covers_every_file() -> None:
    files = sorted(p.name for p in BAD.glob("*.yaml"))
    assert files == sorted(EXPECTED)
    assert len(files) >= 25


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bad_tree_gives_exact_message(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(BAD)
    assert [str(d) for d in validate_tree(name)] == EXPECTED[name]


def test_validate_cli_prints_one_line_per_problem(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    monkeypatch.chdir(BAD)
    assert main(["validate", "14_unknown_param.yaml", "11_unknown_node.yaml"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == EXPECTED["14_unknown_param.yaml"] + EXPECTED["11_unknown_node.yaml"]
    assert "Traceback" not in "".join(err)


@pytest.mark.parametrize("path", sorted(GOOD.glob("*.yaml")), ids=lambda p: p.name)
def test_valid_tree_validates_silently(path: Path, capsys) -> None:
    assert main(["validate", str(path)]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


def test_oversized_file_is_refused() -> None:
    data = b"name: t\nroot: {succeed: }\n" + b"# padding\n" * (MAX_FILE_BYTES // 10 + 1)
    with pytest.raises(TreeError, match="tree files are limited to"):
        parse_yaml(data, "big.yaml")


def test_alias_bomb_is_refused_before_expansion() -> None:
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n" for p, c in zip("abcdefgh", "bcdefghi")
    )
    with pytest.raises(TreeError, match="anchors and aliases"):
        parse_yaml(bomb.encode(), "bomb.yaml")


def test_a_bare_equals_key_is_a_tree_error_at_its_line() -> None:
    """PyYAML reads a bare '=' as its 'value' tag and cannot construct it (found by the fuzz test below)."""
    with pytest.raises(TreeError, match=r"eq\.yaml:3:14: mapping keys must be plain strings"):
        parse_yaml(b"name: t\nroot: {succeed: }\nblackboard: {=: false, b: false}\n", "eq.yaml")


# ------------------------------------------------------------------ property-based
_VALID = [p.read_text() for p in sorted(GOOD.glob("*.yaml"))]


def _mutate(text: str, rng: random.Random) -> str:
    """One random edit of the kind people make: characters, lines, indentation, names."""
    lines = text.splitlines()
    choice = rng.randrange(7)
    i = rng.randrange(len(lines))
    if choice == 0:  # delete a line
        del lines[i]
    elif choice == 1:  # duplicate a line
        lines.insert(i, lines[i])
    elif choice == 2:  # change indentation
        lines[i] = " " * rng.randrange(0, 9) + lines[i].lstrip()
    elif choice == 3:  # replace a character
        if lines[i]:
            j = rng.randrange(len(lines[i]))
            lines[i] = lines[i][:j] + rng.choice(string.printable) + lines[i][j + 1 :]
    elif choice == 4:  # swap two lines
        j = rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    elif choice == 5:  # replace a value with another type
        if ":" in lines[i]:
            head = lines[i].split(":")[0]
            lines[i] = head + ": " + rng.choice(["", "3", "-1", "[]", "{}", "'{x}'", "null", "true", "'a b'", "[1, {a: 2}]"])
    else:  # truncate
        lines = lines[: i + 1]
        lines[-1] = lines[-1][: rng.randrange(len(lines[-1]) + 1)]
    return "\n".join(lines) + "\n"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(st.integers(0, len(_VALID) - 1), st.integers(0, 2**32), st.integers(1, 4))
def test_loader_only_raises_its_own_error(tmp_path_factory, which: int, seed: int, edits: int) -> None:
    rng = random.Random(seed)
    text = _VALID[which]
    for _ in range(edits):
        text = _mutate(text, rng)
    folder = tmp_path_factory.mktemp("mut")
    for p in GOOD.glob("*.yaml"):  # subtrees the mutated file may include
        (folder / p.name).write_text(p.read_text())
    (folder / "parts").mkdir()
    for p in (GOOD / "parts").glob("*.yaml"):
        (folder / "parts" / p.name).write_text(p.read_text())
    path = folder / "mutated.yaml"
    path.write_text(text)
    try:
        load_tree(path)
    except TreeError as exc:
        assert exc.diagnostics, "a TreeError always carries at least one diagnostic"
        for d in exc.diagnostics:
            assert d.line >= 1 and d.column >= 1 and d.message
