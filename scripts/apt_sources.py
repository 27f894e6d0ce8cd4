"""Read apt's sources (classic one-line and deb822 formats) and plan the backports source setup needs.

Standard library only: ``scripts/setup.sh`` runs it before the project's packages are usable.

    python3 scripts/apt_sources.py plan  [--etc-apt /etc/apt] [--codename bookworm]
    python3 scripts/apt_sources.py write [--etc-apt /etc/apt] [--codename bookworm]

``plan`` prints one ``key=value`` per line (``mirror``, ``backports``: present/missing, ``file``:
what ``write`` would create); ``write`` adds ``sources.list.d/<codename>-backports.sources``
(deb822) pointing at the mirror apt already uses for ``<codename>``, unless an enabled backports
entry exists. Exit 2 with a message naming the problem and the fix when no usable Debian entry
is found.

Only what apt itself reads counts: active lines of ``sources.list`` and ``sources.list.d/*.list``,
and the fields of ``sources.list.d/*.sources`` stanzas (comment lines and ``Enabled: no`` stanzas
are ignored), so a mirror named in a comment, such as the snapshot archive in a stock image's
``debian.sources``, is never picked.
"""

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

DEFAULT_MIRROR = "http://deb.debian.org/debian"
KEYRING = "/usr/share/keyrings/debian-archive-keyring.gpg"


@dataclass(frozen=True)
class Entry:
    """One (type, URI, suite) that apt would use, and the file it came from."""
    type: str
    uri: str
    suite: str
    source: Path


def _one_line_entries(path: Path) -> list[Entry]:
    entries = []
    for line in path.read_text(errors="replace").splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        words = line.split()
        if words[0] not in ("deb", "deb-src"):
            continue
        rest = words[1:]
        if rest and rest[0].startswith("["):  # options: [arch=amd64 signed-by=...]
            while rest and not rest[0].endswith("]"):
                rest = rest[1:]
            rest = rest[1:]
        if len(rest) >= 2:
            entries.append(Entry(words[0], rest[0].rstrip("/"), rest[1], path))
    return entries


def _deb822_stanzas(text: str) -> list[dict[str, str]]:
    stanzas, current, key = [], {}, None
    for raw in text.splitlines():
        if raw.startswith("#"):
            continue
        if not raw.strip():
            if current:
                stanzas.append(current)
            current, key = {}, None
            continue
        if raw[0] in " \t" and key is not None:  # continuation line
            current[key] += " " + raw.strip()
            continue
        if ":" in raw:
            key, value = raw.split(":", 1)
            key = key.strip().lower()
            current[key] = value.strip()
    if current:
        stanzas.append(current)
    return stanzas


def _deb822_entries(path: Path) -> list[Entry]:
    entries = []
    for stanza in _deb822_stanzas(path.read_text(errors="replace")):
        if stanza.get("enabled", "yes").lower() == "no":
            continue
        for type_ in stanza.get("types", "").split():
            for uri in stanza.get("uris", "").split():
                for suite in stanza.get("suites", "").split():
                    entries.append(Entry(type_, uri.rstrip("/"), suite, path))
    return entries


def read_entries(etc_apt: Path) -> list[Entry]:
    """Every active entry under an ``/etc/apt``-like directory (files that are absent are skipped)."""
    entries = []
    main = etc_apt / "sources.list"
    if main.is_file():
        entries += _one_line_entries(main)
    parts = etc_apt / "sources.list.d"
    if parts.is_dir():
        for path in sorted(parts.iterdir()):
            if path.suffix == ".list" and path.is_file():
                entries += _one_line_entries(path)
            elif path.suffix == ".sources" and path.is_file():
                entries += _deb822_entries(path)
    return entries


def debian_mirror(entries: list[Entry], codename: str) -> str | None:
    """The URI of the first binary entry for the release itself (``<codename>``), security excluded."""
    for entry in entries:
        if entry.type == "deb" and entry.suite == codename and "security" not in entry.uri:
            return entry.uri
    return None


def has_backports(entries: list[Entry], codename: str) -> bool:
    return any(e.type == "deb" and e.suite == f"{codename}-backports" for e in entries)


def backports_stanza(mirror: str, codename: str) -> str:
    return (f"Types: deb\nURIs: {mirror}\nSuites: {codename}-backports\nComponents: main\n"
            f"Signed-By: {KEYRING}\n")


def plan(etc_apt: Path, codename: str) -> dict[str, str]:
    """What ``write`` would do: ``mirror``, ``backports`` (present/missing) and the target ``file``."""
    entries = read_entries(etc_apt)
    mirror = debian_mirror(entries, codename)
    return dict(mirror=mirror or "", backports="present" if has_backports(entries, codename) else "missing",
                file=str(etc_apt / "sources.list.d" / f"{codename}-backports.sources"))


class NoDebianEntry(RuntimeError):
    pass


def write_backports(etc_apt: Path, codename: str) -> Path | None:
    """Add a deb822 backports source beside the release's entry; None if one is already enabled."""
    entries = read_entries(etc_apt)
    if has_backports(entries, codename):
        return None
    mirror = debian_mirror(entries, codename)
    if mirror is None:
        raise NoDebianEntry(
            f"no active 'deb' entry for suite '{codename}' in {etc_apt}/sources.list or {etc_apt}/sources.list.d/, "
            f"so the mirror for {codename}-backports is unknown. Create {etc_apt}/sources.list.d/debian.sources "
            f"with these lines, then re-run 'make setup':\n"
            + backports_stanza(DEFAULT_MIRROR, codename).replace(f"{codename}-backports", codename))
    target = etc_apt / "sources.list.d" / f"{codename}-backports.sources"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(backports_stanza(mirror, codename))
    return target


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=("plan", "write"))
    parser.add_argument("--etc-apt", type=Path, default=Path("/etc/apt"))
    parser.add_argument("--codename", default="bookworm")
    args = parser.parse_args(argv)
    if args.command == "plan":
        for key, value in plan(args.etc_apt, args.codename).items():
            print(f"{key}={value}")
        return 0
    try:
        written = write_backports(args.etc_apt, args.codename)
    except NoDebianEntry as error:
        print(f"[setup] ERROR: {error}", file=sys.stderr)
        return 2
    print(f"wrote {written}" if written else f"{args.codename}-backports already enabled")
    return 0


if __name__ == "__main__":
    sys.exit(main())
