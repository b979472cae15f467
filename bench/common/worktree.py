"""The commit the benches measured, and the files edited in the working tree meanwhile.

Other people may edit (or commit) in the tree during a run of 30 minutes and more, and a
figure then comes from a mix of versions: the report names the commit before the run and
every file whose content changed while each script ran.
"""

from __future__ import annotations

import contextlib
import hashlib
import subprocess
from pathlib import Path

MAX_PATHS = 12  # uncommitted paths named in the header


def _porcelain_paths(porcelain: str) -> list[str]:
    paths = []
    for line in porcelain.splitlines():
        if len(line) > 3:
            path = line[3:].split(" -> ")[-1].strip('"')
            paths.append(path)
    return paths


def _digest(path: Path) -> str:
    """The content of a file (or of every file under a folder), as a hash; "absent" if none."""
    h = hashlib.sha1()
    try:
        if path.is_file():
            h.update(path.read_bytes())
        elif path.is_dir():
            for p in sorted(path.rglob("*")):
                if p.is_file():
                    h.update(str(p.relative_to(path)).encode() + b"\0" + p.read_bytes())
        else:
            return "absent"
    except OSError:
        return "unreadable"
    return h.hexdigest()


class TreeWatch:
    """Snapshots of the working tree, to tell which files changed while a script ran.

    A snapshot hashes every path that ``git status`` lists, and every path it listed
    before, so that a file committed unchanged does not count as changed. The report
    itself (``out``) does not count.
    """

    def __init__(self, root: Path, out: Path) -> None:
        self.root = root
        with contextlib.suppress(ValueError):
            out = out.resolve().relative_to(root)
        self.out = str(out)
        self.seen: set[str] = set()
        self.failed = False

    def git(self, *args: str) -> str | None:
        try:
            r = subprocess.run(
                ["git", *args],
                cwd=self.root,
                capture_output=True,
                text=True,
                timeout=30,
                check=True,
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout

    def head(self) -> str | None:
        head = self.git("rev-parse", "--short", "HEAD")
        return head.strip() if head else None

    def snapshot(self) -> dict[str, str]:
        """Path -> content hash of every path that is, or was, uncommitted; and HEAD."""
        porcelain = self.git("status", "--porcelain", "--untracked-files=all")
        if porcelain is None:
            self.failed = True
            return {}
        dirty = [p for p in _porcelain_paths(porcelain) if p != self.out]
        self.seen.update(dirty)
        snap = {p: _digest(self.root / p) for p in sorted(self.seen)}
        snap[":dirty"] = "\n".join(sorted(dirty))
        snap[":HEAD"] = self.head() or "unknown"
        return snap

    @staticmethod
    def changed(a: dict[str, str], b: dict[str, str]) -> list[str]:
        """Paths whose content differs between two snapshots (HEAD not counted)."""
        keys = {k for k in a.keys() | b.keys() if not k.startswith(":")}
        return sorted(k for k in keys if a.get(k) != b.get(k) and k in a and k in b) + sorted(
            k for k in keys if (k in a) != (k in b)
        )

    def state(self, snap: dict[str, str]) -> str:
        """Short commit, plus "+ uncommitted changes" if the tree differs (the report aside)."""
        head = snap.get(":HEAD", "unknown")
        if head == "unknown":
            return "unknown (git rev-parse failed)"
        state = f"`{head}`"
        if self.failed:
            return f"{state} (git status failed)"
        dirty = [p for p in snap.get(":dirty", "").split("\n") if p]
        if dirty:
            shown = ", ".join(f"`{p}`" for p in dirty[:MAX_PATHS])
            more = f" and {len(dirty) - MAX_PATHS} more" if len(dirty) > MAX_PATHS else ""
            state += f" + uncommitted changes ({len(dirty)} paths: {shown}{more})"
        return state

    @classmethod
    def during(cls, first: dict[str, str], last: dict[str, str]) -> str:
        """What changed between the first snapshot and the last, for the report's header."""
        out = []
        if last.get(":HEAD") != first.get(":HEAD"):
            out.append(f"HEAD moved to `{last.get(':HEAD')}`")
        if changed := cls.changed(first, last):
            files = "file" if len(changed) == 1 else "files"
            out.append(f"{len(changed)} {files} edited ({', '.join(f'`{p}`' for p in changed)})")
        return "; ".join(out)
