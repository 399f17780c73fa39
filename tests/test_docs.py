"""Every shell and Python block of README.md and docs/*.md runs as written, so none goes stale.

A fenced block says what it is by its language: ``sh``/``bash`` blocks run in bash (``set -euo
pipefail``), ``python`` blocks in this interpreter; ``text``/``toml``/``csv``/``json`` are not commands
(TOML blocks must parse). A block whose first line is a comment ``# not run: WHY`` (or ``# not run by
...: WHY``) is skipped with that reason: the reader sees it as a comment. Anything else is an error.

The blocks of one document run in order in one temporary working folder, as a reader runs them one after
another (a later block may use an earlier one's outputs): the repository's top-level entries are linked
into it and ``../shared`` points at the shared data, so the paths the docs show resolve. The set-up steps
of the two commands (``python3 -m venv .venv``, ``. .venv/bin/activate``, ``pip install -e ...``) are this
test session's own environment: they are not run, but the extras they name must exist in pyproject.toml,
and any other virtual environment a block sets up (``.venv-blender``) must already exist, else the block
is skipped saying so. A block skips with the reason where the shared data, the tracker's environment or
Dask it needs is absent.

A block that starts a server (``facebank live``, ``facebank view``) runs until it prints its ready line
(``listening: ...`` / ``viewer: http://...``), is stopped with Ctrl-C and must not have failed. Every block
must exit 0, and every output it names (``-o``, ``--out``, ``--record``, ``--save``) must exist afterwards.

Cheap checks of the prose: relative links and their anchors exist, repository paths in inline code exist,
and the flags of every inline ``facebank COMMAND ...`` and ``python benchmarks/X.py ...`` exist.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import threading
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared"))  # the folder holding data/
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

RUN_SHELL = {"sh", "bash"}
RUN_PYTHON = {"python"}
NOT_COMMANDS = {"text", "toml", "csv", "json"}
NOT_RUN = re.compile(r"^#\s*not run\b[^:\n]*:\s*(\S.*)$")
READY = re.compile(r"^(listening: |viewer: http)")
OUTPUT_FLAGS = {"-o", "--out", "--record", "--save"}
BLOCK_TIMEOUT = 300.0    # s, one block (a loaded 2-core machine)
SERVER_DEADLINE = 180.0  # s, for a server's ready line
SKIP_LINKS = {".git", "out", "facebank-out", "facebank-batch", "__pycache__", ".pytest_cache", ".hypothesis"}


@dataclass(frozen=True)
class Block:
    doc: Path
    line: int        # 1-based line of the opening fence
    lang: str
    text: str

    @property
    def where(self) -> str:
        return f"{self.doc.relative_to(REPO)}:{self.line}"


def read_blocks(doc: Path) -> list[Block]:
    """The fenced blocks of a markdown file (indented fences included), in order."""
    blocks, lines = [], doc.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)```(\S*)\s*$", lines[i])
        if not m:
            i += 1
            continue
        indent, lang, start, body = m.group(1), m.group(2), i + 1, []
        i += 1
        while i < len(lines) and not re.match(r"^\s*```\s*$", lines[i]):
            body.append(lines[i][len(indent):] if lines[i].startswith(indent) else lines[i].lstrip())
            i += 1
        if i == len(lines):
            raise AssertionError(f"{doc.relative_to(REPO)}:{start}: a fenced block is never closed")
        blocks.append(Block(doc, start, lang, "\n".join(body) + "\n"))
        i += 1
    return blocks


ALL = [b for d in DOCS for b in read_blocks(d)]
RUNNABLE = [b for b in ALL if b.lang in RUN_SHELL | RUN_PYTHON]


# -- prose checks ------------------------------------------------------------------------------------

def test_every_block_says_what_it_is():
    bad = [f"{b.where}: ```{b.lang or '(no language)'}" for b in ALL
           if b.lang not in RUN_SHELL | RUN_PYTHON | NOT_COMMANDS]
    assert not bad, ("a fenced block needs a language: sh/bash or python (run by this test), or "
                     f"{'/'.join(sorted(NOT_COMMANDS))} (not run): " + "; ".join(bad))


def test_readme_is_short():
    n = len((REPO / "README.md").read_text(encoding="utf-8").splitlines())
    assert n <= 260, f"README.md: {n} lines, expected at most ~250 (detail goes to docs/)"


@pytest.mark.parametrize("block", [b for b in ALL if b.lang == "toml"], ids=lambda b: b.where)
def test_toml_blocks_parse(block):
    try:
        tomllib.loads(block.text)
    except tomllib.TOMLDecodeError as exc:
        pytest.fail(f"{block.where}: not valid TOML ({exc})")


def _slug(heading: str) -> str:
    s = re.sub(r"[`*_]", "", heading.strip().lower())
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _prose(doc: Path) -> str:
    """The text outside fenced blocks."""
    return re.sub(r"(?ms)^\s*```.*?^\s*```\s*$", "", doc.read_text(encoding="utf-8"))


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: str(d.relative_to(REPO)))
def test_links_resolve(doc):
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", _prose(doc)):
        if re.match(r"^[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md":
            slugs = {_slug(h) for h in re.findall(r"(?m)^#+\s+(.*)$", _prose(dest))}
            if anchor not in slugs:
                bad.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert not bad, f"{doc.relative_to(REPO)}: " + "; ".join(bad)


def _spans(doc: Path) -> list[str]:
    return [s.replace("\\|", "|") for s in re.findall(r"`([^`\n]+)`", _prose(doc))]


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: str(d.relative_to(REPO)))
def test_repository_paths_exist(doc):
    roots = ("facebank/", "examples/", "benchmarks/", "tests/", "tools/", "docs/", ".ci/")
    bad = sorted({s for s in _spans(doc) if s.startswith(roots) and " " not in s
                  and not any(c in s for c in "*<>{}")
                  and not (REPO / s.rstrip("/")).exists()})
    assert not bad, f"{doc.relative_to(REPO)}: these paths do not exist: {', '.join(bad)}"


def _cli_options() -> dict[str, set[str]]:
    from facebank.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return {name: {o for a in p._actions for o in a.option_strings} for name, p in sub.choices.items()}


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: str(d.relative_to(REPO)))
def test_inline_commands_have_their_flags(doc):
    options = _cli_options()
    bad = []
    for span in _spans(doc):
        words = span.split()
        if len(words) >= 2 and words[0] == "facebank" and words[1] in options:
            command, flags = words[1], words[2:]
        elif len(words) >= 2 and words[0] in options and words[1].startswith("-"):
            command, flags = words[0], words[1:]
        elif len(words) >= 2 and words[0] == "python" and words[1].startswith("benchmarks/"):
            script = REPO / words[1]
            if not script.exists():
                bad.append(f"`{span}`: no {words[1]}")
                continue
            source = script.read_text(encoding="utf-8")
            bad += [f"`{span}`: {words[1]} has no {f}" for f in words[2:]
                    if f.startswith("--") and f'"{f.split("=")[0]}"' not in source]
            continue
        else:
            continue
        for f in flags:
            name = f.split("=")[0]
            if re.match(r"^--?[a-z]", name) and name not in options[command]:
                bad.append(f"`{span}`: facebank {command} has no {name}")
    assert not bad, f"{doc.relative_to(REPO)}: " + "; ".join(bad)


# -- running the blocks ------------------------------------------------------------------------------

_STATE: dict[Path, dict] = {}


def _workdir(doc: Path, factory) -> Path:
    """One working folder per document: the repository's entries linked in, ../shared -> the shared data."""
    state = _STATE.get(doc)
    if state is None:
        root = factory.mktemp(re.sub(r"\W", "-", doc.stem))
        work = root / "repo"
        work.mkdir()
        for entry in REPO.iterdir():
            if entry.name not in SKIP_LINKS:
                (work / entry.name).symlink_to(entry, target_is_directory=entry.is_dir())
        if SHARED.exists():
            (root / "shared").symlink_to(SHARED, target_is_directory=True)
        state = _STATE[doc] = {"work": work, "done": {}}
    return state["work"]


def _logical_lines(text: str) -> list[str]:
    out, cur = [], ""
    for line in text.splitlines():
        if line.rstrip().endswith("\\"):
            cur += line.rstrip()[:-1] + " "
            continue
        out.append(cur + line)
        cur = ""
    if cur:
        out.append(cur)
    return out


def _extras() -> set[str]:
    data = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    return set(data["project"].get("optional-dependencies", {}))


def _setup_step(words: list[str], work: Path) -> tuple[bool, str | None]:
    """(is a set-up step, why the block cannot run here or None). Set-up steps are not run: the test
    session's own environment stands for .venv; another environment must already be there."""
    joined = " ".join(words)
    venv = (re.match(r"^python3(?:\.\d+)?\s+-m\s+venv\s+(\S+)$", joined)
            or re.match(r"^(?:\.|source)\s+(\S+)/bin/activate$", joined)
            or re.match(r"^(\S+)/bin/pip\s+install\b", joined))
    if venv:
        env = venv.group(1).rstrip("/")
        if env != ".venv" and not (work / env / "bin" / "python").exists():
            return True, f"{env} is not set up here (the block's own first line sets it up)"
        return True, None
    if words[:2] == ["pip", "install"] or words[1:4] == ["-m", "pip", "install"]:
        for w in words:
            m = re.match(r"^\.\[([\w,-]+)\]$", w)
            if m:
                missing = set(m.group(1).split(",")) - _extras()
                assert not missing, f"pip install {w}: pyproject.toml has no extra {', '.join(sorted(missing))}"
        return True, None
    return False, None


def _needs(block: Block, commands: list[list[str]], work: Path) -> str | None:
    """Why this block cannot run here, or None."""
    for rel in sorted(set(re.findall(r"\.\./shared/data/[\w./-]+", block.text))):
        if not (work / rel).exists():
            return f"real data not found at {rel} (set FACEBANK_SHARED to the folder holding data/)"
    for rel in sorted(set(re.findall(r"[\w./-]+\.toml", block.text))):
        source = _bank_source(work / rel)
        if source is not None and not source.exists():
            return (f"real data not found at {os.path.relpath(source, work)} (the bank of {rel}; set "
                    "FACEBANK_SHARED to the folder holding data/)")
    for words in commands:
        if words[:2] == ["facebank", "track"] and "--setup" not in words:
            from facebank.track import tracker_python

            if tracker_python() is None and not (work / ".venv-track" / "bin" / "python").exists():
                return "the tracker's environment is not set up (facebank track --setup prints the lines)"
        if words[:2] == ["facebank", "batch"]:
            if importlib.util.find_spec("distributed") is None:
                return "Dask is not installed (pip install -e '.[batch]')"
        if words[:2] in (["facebank", "live"], ["facebank", "view"]):
            port = _server_port(words)
            if port is not None and not _port_free(*port):
                return f"{port[0]} port {port[1]} is in use by another program"
    return None


def _bank_source(path: Path) -> Path | None:
    """A character file's ``[bank] source`` as the block's working folder sees it, or None."""
    if not path.is_file():
        return None
    try:
        source = tomllib.loads(path.read_text(encoding="utf-8")).get("bank", {}).get("source")
    except tomllib.TOMLDecodeError:
        return None
    return Path(os.path.normpath(path.parent / source)) if isinstance(source, str) else None


def _server_port(words: list[str]) -> tuple[str, int] | None:
    def value(flag):
        return words[words.index(flag) + 1] if flag in words[:-1] else None

    if words[1] == "live":
        listen = value("--listen")
        return ("udp", int(listen.rsplit(":", 1)[1]) if listen else (11111 if value("--input") == "livelink" else 9000))
    port = int(value("--port") or 8080)
    return None if port == 0 else ("tcp", port)


def _port_free(kind: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _outputs(commands: list[list[str]]) -> list[str]:
    return [words[i + 1] for words in commands for i, w in enumerate(words[:-1])
            if w in OUTPUT_FLAGS and words[0] in ("facebank", "python")]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["MPLBACKEND"] = "Agg"
    env["BROWSER"] = "true"      # `facebank view` opens the page with `true URL`: no browser here
    env.pop("FACEBANK_SHARED", None)
    return env


def _prepare(block: Block, work: Path) -> tuple[str, list[list[str]], str | None]:
    """The script to run, its commands (as words) and why it cannot run here (or None)."""
    first = block.text.lstrip().splitlines()[0] if block.text.strip() else ""
    m = NOT_RUN.match(first)
    if m:
        return "", [], f"not run, the block says: {m.group(1)}"
    if block.lang in RUN_PYTHON:
        return block.text, [], _needs(block, [], work)
    kept, commands, why = [], [], None
    for line in _logical_lines(block.text):
        segments = []
        for seg in line.split("&&"):
            words = shlex.split(seg, comments=True)
            if not words:
                continue
            setup, reason = _setup_step(words, work)
            why = why or reason
            if not setup:
                segments.append(seg.strip())
                commands.append(words)
        if segments:
            kept.append(" && ".join(segments))
    return "set -euo pipefail\n" + "\n".join(kept) + "\n", commands, why or _needs(block, commands, work)


def _tail(text: str, n: int = 3000) -> str:
    return text if len(text) <= n else "..." + text[-n:]


def _run(block: Block, work: Path) -> None:
    script, commands, why = _prepare(block, work)
    if why:
        pytest.skip(f"{block.where}: {why}")
    path = work.parent / f"block-{block.line}.{'py' if block.lang in RUN_PYTHON else 'sh'}"
    path.write_text(script, encoding="utf-8")
    argv = [sys.executable, str(path)] if block.lang in RUN_PYTHON else ["bash", str(path)]
    server = any(w[:2] in (["facebank", "live"], ["facebank", "view"]) for w in commands)
    if server:
        _run_server(block, argv, work)
    else:
        try:
            proc = subprocess.run(argv, cwd=work, env=_env(), capture_output=True, text=True,
                                  timeout=BLOCK_TIMEOUT, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired as exc:
            pytest.fail(f"{block.where}: still running after {BLOCK_TIMEOUT:.0f} s\n{_tail(str(exc.stdout))}")
        if proc.returncode != 0:
            pytest.fail(f"{block.where}: exit status {proc.returncode}\n--- stdout\n{_tail(proc.stdout)}"
                        f"\n--- stderr\n{_tail(proc.stderr)}")
    missing = [o for o in _outputs(commands) if not (work / o).exists()]
    assert not missing, f"{block.where}: the block names outputs it did not write: {', '.join(missing)}"


def _run_server(block: Block, argv: list[str], work: Path) -> None:
    proc = subprocess.Popen(argv, cwd=work, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, text=True, start_new_session=True)
    lines: list[str] = []
    ready = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if READY.match(line):
                ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    deadline = time.monotonic() + SERVER_DEADLINE
    while time.monotonic() < deadline and not ready.is_set() and proc.poll() is None:
        ready.wait(0.2)
    early = proc.poll()
    if early is None:
        os.killpg(proc.pid, signal.SIGINT)   # Ctrl-C: a recording is closed cleanly
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(timeout=10)
    out = "".join(lines)
    if not ready.is_set():
        status = f"exited with status {early}" if early is not None else "still starting"
        pytest.fail(f"{block.where}: no ready line (listening: / viewer: http) within {SERVER_DEADLINE:.0f} s; "
                    f"{status}\n{_tail(out)}")
    if early is not None:
        pytest.fail(f"{block.where}: the server exited by itself (status {early}) instead of serving\n{_tail(out)}")
    assert proc.returncode in (0, 130, -signal.SIGINT), \
        f"{block.where}: stopped by Ctrl-C with status {proc.returncode}\n{_tail(out)}"


@pytest.mark.parametrize("block", RUNNABLE, ids=lambda b: b.where)
def test_block_runs(block, tmp_path_factory):
    work = _workdir(block.doc, tmp_path_factory)
    done = _STATE[block.doc]["done"]
    for earlier in RUNNABLE:  # a block may use what an earlier one of its document wrote
        if earlier.doc == block.doc and earlier.line < block.line and earlier.line not in done:
            try:
                _run(earlier, work)
                done[earlier.line] = "passed"
            except pytest.skip.Exception:
                done[earlier.line] = "skipped"
            except BaseException as exc:  # noqa: BLE001 - reported on this block
                done[earlier.line] = "failed"
                pytest.fail(f"{block.where}: an earlier block of the document failed ({earlier.where}): {exc}")
    done[block.line] = "failed"
    try:
        _run(block, work)
    except pytest.skip.Exception:
        done[block.line] = "skipped"
        raise
    done[block.line] = "passed"
