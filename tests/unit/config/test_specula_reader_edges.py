"""Issue 30: one reader of SPECULA parameter files refuses, naming the file (exit 2 from
the CLI, one ``error:`` line), what is not a mapping of objects: binary bytes, Latin-1
text, a list or an integer at the top level or where an object is expected, non-string
parameter names, a class that is not a name, non-finite numbers."""

from __future__ import annotations

import pytest

from morfeo_calib.config.specula_import import SpeculaImportError, import_specula

MAIN = "main:\n  class: 'SimulParams'\n  pixel_pupil: 160\n  pixel_pitch: 0.05\n"


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (bytes(range(256)) * 4, "binary file"),
        ("main:\n  class: 'Simul\xe9'\n".encode("latin-1"), "not UTF-8 text (byte 0xe9"),
        (b"- a\n- b\n", "mapping of objects, not a list"),
        (b"42\n", "mapping of objects, not an integer (42)"),
        (b"", "not nothing (an empty document)"),
        (b"main: [1, 2]\n", "main: an object is a mapping of its parameters, not a list"),
        (b"main: 7\n", "main: an object is a mapping of its parameters, not an integer"),
        (b"main:\n  class: 'SimulParams'\n  1: 2\n", "main.1: a parameter name must be a string"),
        (b"main:\n  class: 'SimulParams'\n  inputs: 3\n", "main.inputs: expected a mapping"),
        (b"main:\n  class: [SimulParams]\n", "main.class: expected a SPECULA class name"),
        (b"main: {class: SimulParams\n", "invalid YAML at line"),
        (b"a: &a [x, x, x, x, x, x, x, x, x, x]\n" + b"".join(
            f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n".encode()
            for p, c in zip("abcdef", "bcdefg", strict=True)), "YAML nodes"),
    ],
    ids=["binary", "latin1", "list", "int", "empty", "obj-list", "obj-int", "int-key",
         "inputs-int", "class-list", "truncated", "billion-laughs"],
)  # fmt: skip
def test_unreadable_specula_files_are_refused_naming_the_file(tmp_path, content, words):
    p = tmp_path / "params.yml"
    p.write_bytes(content)
    with pytest.raises(SpeculaImportError) as exc:
        import_specula([p])
    msg = str(exc.value)
    assert "params.yml" in msg and words in msg, msg


def test_an_override_file_is_read_by_the_same_reader(tmp_path):
    main = tmp_path / "main.yml"
    main.write_text(MAIN)
    over = tmp_path / "over.yml"
    over.write_bytes("main_override:\n  pixel_pitch: caf\xe9\n".encode("latin-1"))
    with pytest.raises(SpeculaImportError, match=r"over\.yml.*not UTF-8"):
        import_specula([main, over])


def test_a_non_finite_number_is_refused(tmp_path):
    p = tmp_path / "p.yml"
    p.write_text(MAIN.replace("0.05", ".inf"))
    with pytest.raises(SpeculaImportError, match="main.pixel_pitch: expected a finite number"):
        import_specula([p])
