"""The workspace fence on real files: names resolved inside one folder or refused, suffixes per
kind, no overwrite without confirmation, and refusals that say nothing about what lies outside.
A hypothesis test throws random names (``..``, ``/``, ``~``, NUL, long names, links) at it."""

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from console.workspace import KINDS, MAX_NAME_BYTES, Workspace, WorkspaceError, WorkspaceFileExists


@pytest.fixture
def tree(tmp_path):
    """``tmp/ws`` (the workspace, with links in it) beside ``tmp/outside`` (a secret and a folder)."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.toml").write_text("password = 'hunter2'\n")
    (outside / "run.mcap").write_bytes(b"\x89MCAP0\r\n")
    ws = tmp_path / "ws"
    (ws / "sub").mkdir(parents=True)
    (ws / "sub" / "mine.toml").write_text("a = 1\n")
    (ws / "notes.txt").write_text("not a config\n")
    links = {
        "in": "sub",  # a folder inside
        "mine.toml": "sub/mine.toml",  # a file inside
        "out": str(outside),  # a folder outside, absolute
        "up": "..",  # the parent, relative
        "etc": "/etc",
        "secret.toml": str(outside / "secret.toml"),  # an existing file outside
        "gone.toml": str(outside / "gone.toml"),  # a dangling link outside
        "loop": "loop",
        "loop.toml": "loop.toml",
        "notes.toml": "notes.txt",  # a .toml name leading to another kind of file
    }
    for name, target in links.items():
        os.symlink(target, ws / name)
    return Workspace(ws), outside


def _listing(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_relative_name_resolves_inside_and_links_inside_are_followed(tree):
    ws, _ = tree
    assert ws.resolve("configs/a.toml", kind="config") == ws.root / "configs" / "a.toml"
    assert ws.resolve("sub/../b.toml", kind="config") == ws.root / "b.toml"
    assert ws.resolve("in/c.toml", kind="config") == ws.root / "sub" / "c.toml"
    assert ws.reading("mine.toml", kind="scenario") == ws.root / "sub" / "mine.toml"
    assert ws.resolve(Path("recordings") / "r.mcap", kind="recording") == ws.root / "recordings" / "r.mcap"


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("/etc/passwd.toml", "is an absolute path"),
        ("../x.toml", "is outside the workspace"),
        ("../../../../../../etc/x.toml", "is outside the workspace"),
        ("sub/../../x.toml", "is outside the workspace"),
        ("out/x.toml", "is outside the workspace"),
        ("up/x.toml", "is outside the workspace"),
        ("etc/x.toml", "is outside the workspace"),
        ("secret.toml", "is outside the workspace"),
        ("gone.toml", "is outside the workspace"),
        ("~/x.toml", "starts with ~"),
        ("~root/x.toml", "starts with ~"),
        ("a\x00.toml", "control character"),
        ("a\nb.toml", "control character"),
        ("x" * (MAX_NAME_BYTES + 1) + ".toml", f"longer than {MAX_NAME_BYTES} bytes"),
        ("a/" * 600 + "x.toml", "longer than 1024 characters"),
        ("\ud800.toml", "cannot be encoded"),
        ("", "no file name given"),
        ("   ", "no file name given"),
        ("x.txt", r"must end in .toml"),
        (".toml", r"must end in .toml"),
        ("..", r"must end in .toml"),
        ("notes.toml", "leads to 'notes.txt', which does not end in .toml"),
    ],
)
def test_names_are_refused_with_the_name_and_the_reason(tree, name, words):
    ws, outside = tree
    before = _listing(outside), _listing(ws.root)
    for call in (ws.resolve, ws.reading, ws.writing):
        with pytest.raises(WorkspaceError) as err:
            call(name, kind="config")
        message = str(err.value)
        assert words in message
        assert repr(name[:80]) in message or "no file name" in message
        if "outside" in words or "absolute" in words:
            assert str(ws.root) in message
        assert "hunter2" not in message and str(outside) not in message
    assert (_listing(outside), _listing(ws.root)) == before  # nothing written, anywhere


def test_a_refusal_outside_reads_the_same_whether_the_file_exists_or_not(tree):
    ws, _ = tree

    def message(name):
        with pytest.raises(WorkspaceError) as err:
            ws.reading(name, kind="scenario")
        return str(err.value).replace(repr(name), "NAME")

    for there, missing in (
        ("../outside/secret.toml", "../outside/nothing.toml"),
        ("out/secret.toml", "out/nothing.toml"),
        ("secret.toml", "gone.toml"),  # a link to an existing file, a link to a missing one
        ("up/outside/secret.toml", "up/outside/nothing.toml"),
        ("/etc/passwd", "/etc/no-such-file-here"),
        ("/etc/passwd.toml", "/etc/no-such-file.toml"),
    ):
        assert message(there) == message(missing)


def test_the_suffix_is_the_kinds(tree):
    ws, _ = tree
    assert set(KINDS) == {"config", "scenario", "recording"}
    ws.resolve("a.toml", kind="config")
    ws.resolve("a.toml", kind="scenario")
    ws.resolve("a.mcap", kind="recording")
    with pytest.raises(WorkspaceError, match=r"must end in \.mcap"):
        ws.resolve("a.toml", kind="recording")
    with pytest.raises(WorkspaceError, match=r"must end in \.toml"):
        ws.resolve("a.mcap", kind="config")
    with pytest.raises(ValueError, match="kind"):
        ws.resolve("a.toml", kind="anything")


def test_reading_wants_an_existing_file_inside(tree):
    ws, _ = tree
    with pytest.raises(WorkspaceError, match=rf"no file 'scenarios/none\.toml' in the workspace {ws.root}"):
        ws.reading("scenarios/none.toml", kind="scenario")
    (ws.root / "dir.toml").mkdir()
    with pytest.raises(WorkspaceError, match="is not a file"):
        ws.reading("dir.toml", kind="scenario")
    with pytest.raises(WorkspaceError, match="cannot be read"):
        ws.reading("loop.toml", kind="scenario")  # a link to itself


def test_writing_creates_a_new_file_and_never_replaces_one_without_confirmation(tree):
    ws, _ = tree
    path = ws.writing("configs/deep/new.toml", kind="config")
    assert path == ws.root / "configs" / "deep" / "new.toml" and path.read_bytes() == b""
    path.write_text("kept = true\n")
    with pytest.raises(WorkspaceFileExists, match="exists already") as err:
        ws.writing("configs/deep/new.toml", kind="config")
    assert err.value.path == path and err.value.name == "configs/deep/new.toml"
    assert path.read_text() == "kept = true\n"
    assert ws.writing("configs/deep/new.toml", kind="config", overwrite=True) == path
    with pytest.raises(ValueError, match="overwrite"):
        ws.writing("configs/deep/new.toml", kind="config", overwrite="yes")
    # a link inside to a file inside is that file: it exists
    with pytest.raises(WorkspaceFileExists):
        ws.writing("mine.toml", kind="config")
    (ws.root / "dir.toml").mkdir()
    os.mkfifo(ws.root / "pipe.toml")
    for name in ("dir.toml", "pipe.toml"):
        with pytest.raises(WorkspaceError, match="is not a file"):
            ws.writing(name, kind="config", overwrite=True)
    with pytest.raises(WorkspaceError, match=r"cannot create the folder 'notes\.txt'"):
        ws.writing("notes.txt/x.toml", kind="config")


def test_the_workspace_folder(tmp_path):
    ws = Workspace(tmp_path / "a" / "b")
    assert not ws.root.exists()  # made on the first write
    ws.writing("x.toml", kind="config")
    assert (tmp_path / "a" / "b" / "x.toml").is_file()
    made = Workspace(tmp_path / "c", create=True)
    assert made.root.is_dir() and made.root == (tmp_path / "c").resolve()
    (tmp_path / "file").write_text("")
    with pytest.raises(WorkspaceError, match="is not a folder"):
        Workspace(tmp_path / "file")
    with pytest.raises(WorkspaceError, match="cannot create it"):
        Workspace(tmp_path / "file" / "below", create=True)
    with pytest.raises(WorkspaceError, match="folder name"):
        Workspace("")


def test_files_lists_the_kinds_files_inside(tree):
    ws, _ = tree
    (ws.root / "scenarios" / "deep").mkdir(parents=True)
    (ws.root / "scenarios" / "a.toml").write_text("")
    (ws.root / "scenarios" / "deep" / "b.toml").write_text("")
    (ws.root / "scenarios" / "c.mcap").write_text("")
    os.symlink(ws.root.parent / "outside" / "secret.toml", ws.root / "scenarios" / "leak.toml")
    assert ws.files(kind="scenario", under="scenarios") == ["scenarios/a.toml", "scenarios/deep/b.toml"]
    assert ws.files(kind="recording", under="nowhere") == []


# -- random names ----------------------------------------------------------------------------

_PARTS = st.sampled_from(
    [
        "..",
        ".",
        "",
        "~",
        "~root",
        "in",
        "out",
        "up",
        "etc",
        "loop",
        "secret.toml",
        "gone.toml",
        "mine.toml",
        "notes.toml",
        "sub",
        "a",
        "b.toml",
        "c.mcap",
        "x" * 255,
        "y" * 256,
        "\x00",
        "a\x00b",
        "é.toml",
        "\udc80",
        "passwd",
        "/",
    ]
)
_NAMES = st.one_of(
    st.lists(_PARTS, max_size=8).map("/".join),
    st.lists(_PARTS, max_size=8).map(lambda parts: "/" + "/".join(parts)),
    st.tuples(st.lists(_PARTS, max_size=6).map("/".join), st.sampled_from([".toml", ".mcap", ""])).map("".join),
    st.text(max_size=300),
    st.text(alphabet="./~\x00ab", max_size=40).map(lambda t: t + ".toml"),
)


@pytest.fixture(scope="module")
def random_tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("random")
    outside = base / "outside"
    outside.mkdir()
    (outside / "secret.toml").write_text("password = 'hunter2'\n")
    ws = base / "ws"
    (ws / "sub").mkdir(parents=True)
    (ws / "sub" / "mine.toml").write_text("a = 1\n")
    (ws / "notes.txt").write_text("")
    for name, target in {
        "in": "sub",
        "mine.toml": "sub/mine.toml",
        "out": str(outside),
        "up": "..",
        "etc": "/etc",
        "secret.toml": str(outside / "secret.toml"),
        "gone.toml": str(outside / "gone.toml"),
        "loop": "loop",
        "notes.toml": "notes.txt",
    }.items():
        os.symlink(target, ws / name)
    return Workspace(ws), outside


def _inside(ws: Workspace, path: Path) -> bool:
    real = Path(os.path.realpath(path))
    return path.is_absolute() and real.is_relative_to(ws.root) and real != ws.root


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=_NAMES, kind=st.sampled_from(sorted(KINDS)), overwrite=st.booleans())
def test_a_random_name_lands_inside_or_is_refused(random_tree, name, kind, overwrite):
    ws, outside = random_tree
    before = _listing(outside)
    for call in (
        lambda: ws.resolve(name, kind=kind),
        lambda: ws.reading(name, kind=kind),
        lambda: ws.writing(name, kind=kind, overwrite=overwrite),
    ):
        try:
            path = call()
        except WorkspaceError as exc:
            assert "hunter2" not in str(exc) and str(outside) not in str(exc)
            continue
        assert _inside(ws, path), (name, path)
        assert path.suffix == KINDS[kind]
    assert _listing(outside) == before
    assert sorted(p.name for p in outside.iterdir()) == ["secret.toml"]
