"""Every command in the README and the manual (``docs/``) runs, or says why it does not.

The convention (also in ``docs/index.md``, "Commands in these pages"):

- A shell session is a ```` ```console ```` block. A line starting with ``$ `` is a
  command, continued on the next line while it ends with ``\\``; the other lines are its
  output as one run printed it (shown, not compared). A command exits 0, or the code its
  trailing comment gives: ``# exits 2``.
- A ```` ```python ```` block is a program, run with this Python.
- ```` ```json ````, ```` ```text ```` and ```` ```mermaid ```` blocks are shown, not run
  (JSON must parse). Any other fence (``sh``, ``bash``, none) is an error: commands go in
  ``console`` blocks.
- ``<!-- not run: REASON -->`` on the line before a block keeps it out of the run (too long
  for the tests, or it needs a display, a cluster, a bucket). Its ``shapdrive`` commands
  are still parsed by the CLI's own parser, its ``make`` targets and scripts must exist,
  and its Python must compile.
- ``<!-- fails: REASON -->`` marks a block that fails on this version for a known bug
  that the page states. The block runs and must fail; once the bug is fixed this test
  fails until the marker goes.

Each document is one session: its blocks run in order, in a scratch folder holding a
copy of ``data/``, so that a later command uses what an earlier one wrote to ``out/``;
nothing is written into the repository (checked). ``shapdrive serve`` runs in the
background until the document ends, on a free port that replaces its port (8000 unless
``--port``) in the document's later commands.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_BYTES = 12_500
DOCUMENTS = [README, *sorted((ROOT / "docs").rglob("*.md"))]

RUN = {"console", "python"}
SHOWN = {"json", "text", "mermaid"}
MARKER = re.compile(r"^\s*<!--\s*(?P<kind>not run|fails):\s*(?P<reason>.*?)\s*-->\s*$")
ANY_MARKER = re.compile(r"^\s*<!--\s*(not run|fails)\b")
FENCE = re.compile(r"^(?P<indent> *)(?P<fence>`{3,})(?P<info>[^`]*)$")
EXITS = re.compile(r"#\s*exits\s+(?P<code>\d+)\s*$")
COMMAND_TIMEOUT_S = 600
SERVER_START_S = 180
LISTENING = re.compile(r"^serving analysis .* at http", re.M)
"""What ``shapdrive serve`` prints once it listens (its log line before that does not match)."""


def rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


@dataclass(frozen=True)
class Command:
    text: str
    exit_code: int
    line: int


@dataclass(frozen=True)
class Block:
    path: Path
    line: int
    lang: str
    body: str
    marker: str | None = None
    reason: str = ""
    commands: tuple[Command, ...] = field(default=())

    @property
    def where(self) -> str:
        return f"{rel(self.path)}:{self.line}"


def console_commands(body: str, first_line: int) -> tuple[Command, ...]:
    """The ``$ `` commands of a console block, continuation lines joined."""
    commands: list[Command] = []
    text: list[str] = []
    start = 0
    for i, line in enumerate(body.splitlines()):
        if text and text[-1].endswith("\\"):
            text.append(line)
            continue
        if text:
            commands.append(_command(text, first_line + start))
            text = []
        if line.startswith("$ "):
            text, start = [line[2:]], i
    if text:
        commands.append(_command(text, first_line + start))
    return tuple(commands)


def _command(lines: list[str], line: int) -> Command:
    text = "\n".join(lines)
    m = EXITS.search(lines[-1])
    return Command(text=text, exit_code=int(m["code"]) if m else 0, line=line)


def blocks(path: Path) -> list[Block]:
    """The fenced blocks of a Markdown file, with the marker on the line before each."""
    lines = path.read_text(encoding="utf-8").splitlines()
    found: list[Block] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence = m["indent"], m["fence"]
        lang = m["info"].strip().split(" ")[0] if m["info"].strip() else ""
        end = i + 1
        while end < len(lines) and lines[end].strip() != fence:
            end += 1
        assert end < len(lines), f"{rel(path)}:{i + 1}: a fence that is never closed"
        body = "\n".join(line.removeprefix(indent) for line in lines[i + 1 : end])
        before = next((lines[j] for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        mk = MARKER.match(before)
        found.append(
            Block(
                path=path,
                line=i + 1,
                lang=lang,
                body=body,
                marker=mk["kind"] if mk else None,
                reason=mk["reason"] if mk else "",
                commands=console_commands(body, i + 2) if lang == "console" else (),
            )
        )
        i = end + 1
    return found


ALL_BLOCKS = [b for doc in DOCUMENTS for b in blocks(doc)]


def test_every_block_is_classified() -> None:
    """Every fence is a console session, a Python program or shown-only text; every
    marker has a reason and sits right before a block it applies to."""
    problems = []
    for b in ALL_BLOCKS:
        if b.lang not in RUN | SHOWN:
            problems.append(
                f"{b.where}: a ```{b.lang} block; commands go in ```console blocks "
                f"(`$ ` prompts), programs in ```python, the rest in ```text"
            )
        if b.marker and b.lang not in RUN:
            problems.append(f"{b.where}: a '{b.marker}' marker on a ```{b.lang} block")
        if b.marker and not b.reason:
            problems.append(f"{b.where}: a '{b.marker}' marker without a reason")
        if b.lang == "console" and not b.commands:
            problems.append(f"{b.where}: a console block with no `$ ` command")
        if b.lang == "json":
            try:
                json.loads(b.body)
            except json.JSONDecodeError as e:
                problems.append(f"{b.where}: JSON that does not parse: {e}")
    marked = {(b.path, b.line) for b in ALL_BLOCKS if b.marker}
    for doc in DOCUMENTS:
        lines = doc.read_text(encoding="utf-8").splitlines()
        for n, line in enumerate(lines, 1):
            if ANY_MARKER.search(line):
                nxt = next((k for k in range(n, len(lines)) if lines[k].strip()), None)
                if nxt is None or (doc, nxt + 1) not in marked:
                    problems.append(f"{rel(doc)}:{n}: a marker with no block right after it")
    assert not problems, "\n".join(problems)


def test_readme_is_a_front_page() -> None:
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, (
        f"README.md is {size:,} bytes, over {README_MAX_BYTES:,}: move the details into docs/"
    )


def github_slug(heading: str) -> str:
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def test_readme_links_exist() -> None:
    """The README is read on GitHub, outside the site's strict build: its relative links
    and their anchors must exist."""
    problems = []
    for target in re.findall(r"\]\(([^)\s]+)\)", README.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+://", target) or target.startswith("mailto:"):
            continue
        path, _, anchor = target.partition("#")
        file = ROOT / path if path else README
        if not file.exists():
            problems.append(f"README.md links to {target}: no such file")
        elif anchor and file.suffix == ".md":
            text = file.read_text(encoding="utf-8")
            slugs = {github_slug(h) for h in re.findall(r"^#+ (.+)$", text, re.M)}
            if anchor not in slugs:
                problems.append(f"README.md links to {target}: no such heading")
    assert not problems, "\n".join(problems)


def makefile_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text(encoding="utf-8")
    return set(re.findall(r"^([A-Za-z][\w-]*)\s*:(?!=)", text, re.M))


def test_commands_not_run_still_parse() -> None:
    """A command kept out of the run is checked as far as it can be without running it."""
    from service.entry import build_parser

    targets = makefile_targets()
    problems = []
    for b in ALL_BLOCKS:
        if b.marker != "not run":
            continue
        if b.lang == "python":
            try:
                compile(textwrap.dedent(b.body), b.where, "exec")  # an excerpt may be indented
            except SyntaxError as e:
                problems.append(f"{b.where}: {e}")
            continue
        for c in b.commands:
            where = f"{rel(b.path)}:{c.line}"
            words = shlex.split(c.text.replace("\\\n", " "), comments=True)
            if words[0] == "shapdrive":
                try:
                    build_parser().parse_args(words[1:])
                except SystemExit:
                    problems.append(f"{where}: the CLI refuses `{c.text}`")
            elif words[0] == "make":
                for t in (w for w in words[1:] if "=" not in w and not w.startswith("-")):
                    if t not in targets:
                        problems.append(f"{where}: the Makefile has no target {t!r}")
            elif (
                words[0].endswith("/python")
                and words[1:2]
                and words[1].endswith(".py")
                and not (ROOT / words[1]).is_file()
            ):
                problems.append(f"{where}: no script {words[1]}")
    assert not problems, "\n".join(problems)


@pytest.mark.slow  # builds the manual (mkdocs)
def test_the_site_build_fails_on_a_broken_link(tmp_path: Path) -> None:
    """``make docs-site``'s own command, on a copy of the manual with a broken link and a
    page left out of the nav, fails (``make test`` runs it before the tests)."""
    recipe = re.search(r"^docs-site:.*\n\t(.+)$", (ROOT / "Makefile").read_text(), re.M)
    assert recipe, "the Makefile has no docs-site recipe"
    command = recipe[1].replace("$(BIN)/", f"{Path(sys.executable).parent}/")
    assert "--strict" in command
    shutil.copytree(ROOT / "docs", tmp_path / "docs", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "mkdocs.yml", tmp_path)
    for name in ("infra", "recorder", "analyzer", "service", "BENCHMARKS.md"):
        (tmp_path / name).symlink_to(ROOT / name)
    with (tmp_path / "docs" / "limits.md").open("a") as f:
        f.write("\n[a page that is not there](no-such-page.md)\n")
    (tmp_path / "docs" / "orphan.md").write_text("# Not in the nav\n")
    r = subprocess.run(
        ["bash", "-c", command], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert r.returncode != 0, f"the site built with a broken link:\n{r.stderr[-2000:]}"
    assert "no-such-page.md" in r.stderr and "orphan.md" in r.stderr, r.stderr[-2000:]


# Running the documents


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def is_server(text: str) -> bool:
    words = shlex.split(text, comments=True)
    return words[:2] == ["shapdrive", "serve"]


@dataclass
class Session:
    """One document's commands, run in order in one scratch folder."""

    work: Path
    env: dict[str, str]
    ports: dict[int, int] = field(default_factory=dict)
    servers: list[subprocess.Popen] = field(default_factory=list)

    def substitute(self, text: str) -> str:
        for old, new in self.ports.items():
            text = re.sub(rf"(localhost|127\.0\.0\.1):{old}\b", rf"\g<1>:{new}", text)
        return text

    def run(self, c: Command) -> tuple[int, str]:
        """Run one command; its exit code and what it printed (for a failure's message)."""
        if is_server(c.text):
            return self.serve(c)
        r = subprocess.run(
            ["bash", "-o", "pipefail", "-c", self.substitute(c.text)],
            cwd=self.work,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=COMMAND_TIMEOUT_S,
        )
        return r.returncode, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"

    def serve(self, c: Command) -> tuple[int, str]:
        """Start ``shapdrive serve`` on a free port; once it listens, go on."""
        words = shlex.split(c.text, comments=True)
        port = 8000
        if "--port" in words:
            k = words.index("--port")
            port = int(words[k + 1])
            del words[k : k + 2]
        new = free_port()
        self.ports[port] = new
        log = self.work / f"serve-{new}.log"
        with log.open("w") as out:
            proc = subprocess.Popen(
                [*words, "--port", str(new)],
                cwd=self.work,
                env=self.env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.servers.append(proc)
        deadline = time.monotonic() + SERVER_START_S
        while time.monotonic() < deadline:
            if LISTENING.search(log.read_text()):
                return 0, ""
            if proc.poll() is not None:
                return proc.returncode, log.read_text()[-3000:]
            time.sleep(0.2)
        return -1, f"not serving after {SERVER_START_S} s:\n{log.read_text()[-3000:]}"

    def python(self, b: Block) -> tuple[int, str]:
        script = self.work / f"block-{b.line}.py"
        script.write_text(b.body)
        r = subprocess.run(
            [sys.executable, script.name],
            cwd=self.work,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=COMMAND_TIMEOUT_S,
        )
        return r.returncode, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"

    def close(self) -> None:
        for proc in self.servers:  # Ctrl-C, as a reader stops it; then the whole group
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()


def snapshot() -> dict[str, float]:
    """What a stray command could change in the repository: data/ and docs/."""
    return {
        rel(p): p.stat().st_mtime
        for top in (ROOT / "data", ROOT / "docs")
        for p in top.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }


def runnable(doc: Path) -> list[Block]:
    return [b for b in blocks(doc) if b.lang in RUN and b.marker != "not run"]


def uses_ray(doc: Path) -> bool:
    return any("--executor ray" in c.text for b in runnable(doc) for c in b.commands)


@pytest.mark.slow  # every command of the manual: training, analyses, Ray
@pytest.mark.parametrize(
    "doc",
    [
        # Ray's own tests run on one worker (their xdist group): a page that starts Ray too
        pytest.param(d, id=rel(d), marks=[pytest.mark.xdist_group("ray")] if uses_ray(d) else [])
        for d in DOCUMENTS
        if runnable(d)
    ],
)
def test_commands_run(doc: Path, tmp_path: Path) -> None:
    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(ROOT / "data", work / "data")
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
        "XDG_CACHE_HOME": str(tmp_path / "cache"),
        "MPLBACKEND": "Agg",
    }
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "SHAPDRIVE_API_KEY", "RAY_ADDRESS"):
        env.pop(name, None)
    before = snapshot()
    session = Session(work=work, env=env)
    problems = []
    try:
        for b in runnable(doc):
            if b.lang == "python":
                results = [(b.where, 0, *session.python(b))]
            else:
                results = []
                for c in b.commands:
                    where = f"{rel(doc)}:{c.line}"
                    results.append((where, c.exit_code, *session.run(c)))
                    if results[-1][2] != c.exit_code:
                        break
            failed = [r for r in results if r[2] != r[1]]
            if b.marker == "fails":
                if not failed:
                    problems.append(
                        f"{b.where}: marked 'fails' but ran: remove the marker and the note"
                    )
            else:
                problems += [
                    f"{where}: exit {rc}, expected {want}\n{out}" for where, want, rc, out in failed
                ]
    finally:
        session.close()
    assert snapshot() == before, "a command wrote into the repository's data/ or docs/"
    assert not problems, "\n\n".join(problems)
