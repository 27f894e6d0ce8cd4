"""scripts/apt_sources.py against the apt layouts a Debian machine can have (fixture directories)."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "apt_sources.py"
spec = importlib.util.spec_from_file_location("apt_sources", SCRIPT)
apt_sources = importlib.util.module_from_spec(spec)
spec.loader.exec_module(apt_sources)

STOCK_DEB822 = """Types: deb
# http://snapshot.debian.org/archive/debian/20250520T000000Z
URIs: http://deb.debian.org/debian
Suites: bookworm bookworm-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
# http://snapshot.debian.org/archive/debian-security/20250520T000000Z
URIs: http://deb.debian.org/debian-security
Suites: bookworm-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
"""
CLASSIC = """# deb http://commented.example.org/debian bookworm main
deb [arch=amd64 signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] http://mirror.example.org/debian/ bookworm main contrib
deb http://security.debian.org/debian-security bookworm-security main
deb-src http://mirror.example.org/debian bookworm main
"""


def _layout(tmp_path: Path, files: dict[str, str]) -> Path:
    etc = tmp_path / "apt"
    (etc / "sources.list.d").mkdir(parents=True)
    for name, text in files.items():
        (etc / name).write_text(text)
    return etc


@pytest.mark.parametrize("files, mirror", [
    ({"sources.list.d/debian.sources": STOCK_DEB822}, "http://deb.debian.org/debian"),  # deb822 only
    ({"sources.list": CLASSIC}, "http://mirror.example.org/debian"),  # classic only, options, trailing /
    ({"sources.list": CLASSIC, "sources.list.d/debian.sources": STOCK_DEB822}, "http://mirror.example.org/debian"),
    ({"sources.list": "# deb http://old.example.org/debian bookworm main\n",
      "sources.list.d/debian.sources": STOCK_DEB822}, "http://deb.debian.org/debian"),  # commented classic line
])
def test_mirror_is_the_one_apt_uses(tmp_path, files, mirror):
    etc = _layout(tmp_path, files)
    written = apt_sources.write_backports(etc, "bookworm")
    assert written == etc / "sources.list.d" / "bookworm-backports.sources"
    stanza = apt_sources._deb822_stanzas(written.read_text())[0]
    assert stanza["uris"] == mirror and stanza["suites"] == "bookworm-backports"
    assert "snapshot" not in written.read_text()
    # the new file is itself read back as an enabled backports entry: a second run adds nothing
    assert apt_sources.write_backports(etc, "bookworm") is None


@pytest.mark.parametrize("files", [
    {"sources.list": CLASSIC + "deb http://mirror.example.org/debian bookworm-backports main\n"},
    {"sources.list.d/debian.sources": STOCK_DEB822,
     "sources.list.d/backports.sources": "Types: deb\nURIs: http://deb.debian.org/debian\n"
                                         "Suites: bookworm-backports\nComponents: main\n"},
    {"sources.list.d/debian.sources": STOCK_DEB822,
     "sources.list.d/backports.list": "deb http://deb.debian.org/debian bookworm-backports main\n"},
])
def test_existing_backports_are_left_alone(tmp_path, files):
    etc = _layout(tmp_path, files)
    before = sorted(p.name for p in (etc / "sources.list.d").iterdir())
    assert apt_sources.write_backports(etc, "bookworm") is None
    assert sorted(p.name for p in (etc / "sources.list.d").iterdir()) == before


def test_disabled_or_commented_backports_do_not_count(tmp_path):
    etc = _layout(tmp_path, {
        "sources.list.d/debian.sources": STOCK_DEB822,
        "sources.list.d/off.sources": "Types: deb\nURIs: http://x.example.org/debian\nSuites: bookworm-backports\n"
                                      "Components: main\nEnabled: no\n",
        "sources.list": "#deb http://deb.debian.org/debian bookworm-backports main\n"})
    assert apt_sources.plan(etc, "bookworm")["backports"] == "missing"
    assert apt_sources.write_backports(etc, "bookworm") is not None


def test_no_debian_entry_fails_with_the_fix(tmp_path):
    etc = _layout(tmp_path, {"sources.list.d/other.sources":
                             "Types: deb\nURIs: https://deb.nodesource.com/node_20.x\nSuites: nodistro\n"})
    result = subprocess.run([sys.executable, str(SCRIPT), "write", "--etc-apt", str(etc)],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert "no active 'deb' entry for suite 'bookworm'" in result.stderr
    assert "Suites: bookworm\n" in result.stderr and "make setup" in result.stderr
    assert not (etc / "sources.list.d" / "bookworm-backports.sources").exists()


def test_missing_directories_are_no_error(tmp_path):
    assert apt_sources.read_entries(tmp_path / "absent") == []
    assert apt_sources.plan(tmp_path / "absent", "bookworm")["mirror"] == ""
